#!/usr/bin/env python3
"""ddn's AI2-THOR sidecar: drives ai2thor's Controller with DDN's settings for ddn's ThorSim.

ddn (Rust) starts this script and speaks protocol "ddn-thor" version 1 with it over stdin
(requests) and stdout (responses). Every message is one line of compact JSON (the header),
followed, for responses that carry a frame, by the raw bytes the header announces: "rgb" bytes
of RGB (height x width x 3, row-major) then "depth" bytes of float32 little-endian metres
(height x width). Nothing else is written to stdout: anything AI2-THOR or Unity prints goes to
stderr, which ddn keeps for its error messages.

1. On start the sidecar sends the handshake {"protocol": "ddn-thor", "version": 1,
   "ai2thor": VERSION}, or the same with "error" when ai2thor cannot be imported.
2. Then one response per request, {"ok": true, ...} or {"ok": false, "error": TEXT}:
   - {"op": "start", "house": HOUSE_JSON, "width": W, "height": H, "platform": null|NAME}
     makes the Controller (DDN's settings below) in the house, or, when it exists, resets
     it to the new house (Controller.reset(scene=...), no Unity restart);
   - {"op": "reset", "x": X, "z": Z, "yaw": DEG, "horizon": DEG} teleports the agent;
   - {"op": "step", "action": "MoveAhead"|"RotateLeft"|"RotateRight"|"LookUp"|"LookDown"|"Done"};
   - {"op": "objects"} lists every object: id, type, centre, pixels in the instance
     segmentation of the current frame, and its 2-D box;
   - {"op": "close"} stops the Controller and ends the sidecar.
   reset and step answer {"ok": true, "success": BOOL, "message": TEXT, "agent": {x, y, z,
   yaw, horizon, camera_y}, "width": W, "height": H, "rgb": N, "depth": M, "seg": S,
   "colors": [[R, G, B, OBJECT_ID], ...]} and the N + M + S bytes: RGB, depth, then the
   instance segmentation frame (H x W x 3 colours; "colors" names the object of each colour).

DDN's AI2-THOR settings (the official environment's): gridSize 0.05 with snapToGrid,
MoveAhead 0.25 m, rotations and looks of 30 degrees, visibilityDistance 1.5, a 90-degree
field of view, 300 x 300 frames, depth and instance segmentation rendered.
"""

import json
import os
import sys

PROTOCOL = "ddn-thor"
VERSION = 1

MOVE_M = 0.25
TURN_DEG = 30
ACTIONS = {
    "MoveAhead": {"action": "MoveAhead", "moveMagnitude": MOVE_M},
    "RotateLeft": {"action": "RotateLeft", "degrees": TURN_DEG},
    "RotateRight": {"action": "RotateRight", "degrees": TURN_DEG},
    "LookUp": {"action": "LookUp", "degrees": TURN_DEG},
    "LookDown": {"action": "LookDown", "degrees": TURN_DEG},
    "Done": {"action": "Done"},
}


class Channel:
    """The protocol's stream: the process's real stdout, kept apart from print()."""

    def __init__(self):
        self.out = os.fdopen(os.dup(1), "wb")
        os.dup2(2, 1)
        sys.stdout = sys.stderr

    def send(self, header, payloads=()):
        self.out.write(json.dumps(header, separators=(",", ":")).encode("utf-8") + b"\n")
        for p in payloads:
            self.out.write(p)
        self.out.flush()


def agent_state(event):
    m = event.metadata
    a = m["agent"]
    camera = m.get("cameraPosition") or {}
    return {
        "x": a["position"]["x"],
        "y": a["position"]["y"],
        "z": a["position"]["z"],
        "yaw": a["rotation"]["y"],
        "horizon": a["cameraHorizon"],
        "camera_y": camera.get("y", a["position"]["y"] + 0.675),
    }


def frame_bytes(event):
    rgb = event.frame
    height, width = int(rgb.shape[0]), int(rgb.shape[1])
    if str(rgb.dtype) != "uint8" or tuple(rgb.shape[2:]) != (3,):
        raise ValueError(f"the RGB frame is {rgb.dtype} of shape {tuple(rgb.shape)}, not uint8 HxWx3")
    depth = getattr(event, "depth_frame", None)
    depth_b = b""
    if depth is not None:
        if str(depth.dtype) != "float32" or sys.byteorder != "little":
            raise ValueError(f"the depth frame is {depth.dtype} on a {sys.byteorder}-endian machine, not little-endian float32")
        depth_b = depth.tobytes()
    return width, height, rgb.tobytes(), depth_b


def segmentation(event):
    seg = getattr(event, "instance_segmentation_frame", None)
    if seg is None:
        return b"", []
    colors = getattr(event, "color_to_object_id", None) or {}
    table = [[int(c[0]), int(c[1]), int(c[2]), oid] for c, oid in colors.items() if isinstance(oid, str)]
    return seg.tobytes(), table


def event_reply(channel, event):
    width, height, rgb, depth = frame_bytes(event)
    seg, colors = segmentation(event)
    m = event.metadata
    channel.send(
        {
            "ok": True,
            "success": bool(m.get("lastActionSuccess", False)),
            "message": m.get("errorMessage") or "",
            "agent": agent_state(event),
            "width": width,
            "height": height,
            "rgb": len(rgb),
            "depth": len(depth),
            "seg": len(seg),
            "colors": colors,
        },
        [rgb, depth, seg],
    )


def objects_reply(channel, event):
    masks = getattr(event, "instance_masks", None) or {}
    boxes = getattr(event, "instance_detections2D", None) or {}
    out = []
    for o in event.metadata.get("objects", []):
        oid = o["objectId"]
        aabb = o.get("axisAlignedBoundingBox") or {}
        c = aabb.get("center") or o["position"]
        mask = masks.get(oid)
        pixels = int(mask.sum()) if mask is not None else 0
        box = boxes.get(oid)
        out.append(
            {
                "id": oid,
                "type": o["objectType"],
                "center": [c["x"], c["y"], c["z"]],
                "pixels": pixels,
                "bbox": [int(v) for v in box] if box is not None and pixels > 0 else None,
            }
        )
    channel.send({"ok": True, "objects": out, "agent": agent_state(event)})


def make_controller(controller_class, req):
    kwargs = dict(
        agentMode="default",
        scene=req["house"],
        gridSize=0.05,
        snapToGrid=True,
        visibilityDistance=1.5,
        fieldOfView=90,
        rotateStepDegrees=TURN_DEG,
        width=int(req.get("width", 300)),
        height=int(req.get("height", 300)),
        renderDepthImage=True,
        renderInstanceSegmentation=True,
    )
    platform = req.get("platform")
    if platform:
        import ai2thor.platform

        kwargs["platform"] = getattr(ai2thor.platform, platform)
    return controller_class(**kwargs)


def serve(channel, controller_class):
    controller = None
    for line in sys.stdin.buffer:
        if not line.strip():
            continue
        try:
            req = json.loads(line)
            op = req.get("op")
            if op == "close":
                if controller is not None:
                    controller.stop()
                channel.send({"ok": True})
                return 0
            if op == "start":
                if controller is None:
                    controller = make_controller(controller_class, req)
                else:
                    # The next house in the same Unity process (ddn reuses a sidecar only
                    # with the same settings).
                    controller.reset(scene=req["house"])
                channel.send({"ok": True, "agent": agent_state(controller.last_event)})
                continue
            if controller is None:
                raise ValueError(f"{op!r} before start")
            if op == "reset":
                y = controller.last_event.metadata["agent"]["position"]["y"]
                event = controller.step(
                    action="TeleportFull",
                    x=float(req["x"]),
                    y=y,
                    z=float(req["z"]),
                    rotation={"x": 0, "y": float(req["yaw"]), "z": 0},
                    horizon=float(req["horizon"]),
                    standing=True,
                )
                event_reply(channel, event)
            elif op == "step":
                action = ACTIONS.get(req.get("action"))
                if action is None:
                    raise ValueError(f"unknown action {req.get('action')!r}, expected one of {sorted(ACTIONS)}")
                event_reply(channel, controller.step(**action))
            elif op == "objects":
                objects_reply(channel, controller.last_event)
            else:
                raise ValueError(f"unknown op {op!r}")
        except Exception as e:  # reported to ddn, which decides what to do with it
            channel.send({"ok": False, "error": f"{type(e).__name__}: {e}"})
    return 0


def main():
    channel = Channel()
    try:
        import ai2thor
        from ai2thor.controller import Controller
    except ImportError as e:
        channel.send(
            {
                "protocol": PROTOCOL,
                "version": VERSION,
                "error": f"ai2thor is not installed for {sys.executable} ({e}); install it with: pip install ai2thor==5.0.0",
            }
        )
        return 3
    channel.send({"protocol": PROTOCOL, "version": VERSION, "ai2thor": getattr(ai2thor, "__version__", "unknown")})
    return serve(channel, Controller)


if __name__ == "__main__":
    sys.exit(main())
