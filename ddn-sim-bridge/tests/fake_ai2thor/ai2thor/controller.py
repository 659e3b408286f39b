"""A fake ai2thor.controller.Controller for ddn's tests.

Kinematics: the agent stands on the floor polygons of the house's rooms; MoveAhead goes
moveMagnitude along the heading, the move snapped to gridSize (ties away from zero), and fails
when the end is off the floor; rotations and looks change the heading and the horizon (-30..60). Frames
are a pattern made from the pose; an object within 4 m and 45 degrees of the heading is a
box in the instance segmentation (later objects painted over earlier ones). Faults for the tests, by environment variable: FAKE_THOR_DIE_AT=N exits at the
N-th step call, FAKE_THOR_HANG_AT=N sleeps there; FAKE_THOR_RECORD=PATH writes the
constructor's arguments (the house replaced by its room count) to PATH as JSON.
"""

import json
import math
import os
import struct
import sys
import time


class Array:
    """The numpy array surface the sidecar uses: shape, dtype, tobytes, sum."""

    def __init__(self, data, shape, dtype, count=0):
        self._data = data
        self.shape = shape
        self.dtype = dtype
        self._count = count

    def tobytes(self):
        return self._data

    def sum(self):
        return self._count


class Event:
    def __init__(self, metadata, frame, depth, masks, boxes, seg, colors):
        self.metadata = metadata
        self.frame = frame
        self.depth_frame = depth
        self.instance_masks = masks
        self.instance_detections2D = boxes
        self.instance_segmentation_frame = seg
        self.color_to_object_id = colors


def inside(polygon, x, z):
    hit = False
    n = len(polygon)
    for i in range(n):
        a, b = polygon[i], polygon[(i + 1) % n]
        if (a["z"] > z) != (b["z"] > z):
            t = (z - a["z"]) / (b["z"] - a["z"])
            if x < a["x"] + t * (b["x"] - a["x"]):
                hit = not hit
    return hit


def snap(v, grid):
    t = v / grid
    return math.copysign(math.floor(abs(t) + 0.5 + 1e-6), t) * grid


def flatten(objects):
    for o in objects:
        yield o
        yield from flatten(o.get("children", []))


class Controller:
    def __init__(
        self,
        agentMode="default",
        scene=None,
        gridSize=0.25,
        snapToGrid=True,
        visibilityDistance=1.5,
        fieldOfView=90,
        rotateStepDegrees=90,
        width=300,
        height=300,
        renderDepthImage=False,
        renderInstanceSegmentation=False,
        platform=None,
        **kwargs,
    ):
        if not isinstance(scene, dict):
            raise ValueError("the fake Controller takes a ProcTHOR house dict as scene")
        record = os.environ.get("FAKE_THOR_RECORD")
        if record:
            args = dict(
                agentMode=agentMode,
                scene=len(scene["rooms"]),
                gridSize=gridSize,
                snapToGrid=snapToGrid,
                visibilityDistance=visibilityDistance,
                fieldOfView=fieldOfView,
                rotateStepDegrees=rotateStepDegrees,
                width=width,
                height=height,
                renderDepthImage=renderDepthImage,
                renderInstanceSegmentation=renderInstanceSegmentation,
                platform=None if platform is None else platform.__name__,
                **kwargs,
            )
            with open(record, "w") as f:
                json.dump(args, f)
        print("fake ai2thor: starting", file=sys.stdout)  # must not reach the protocol stream
        self.grid = gridSize
        self.width, self.height = width, height
        self.resets = 0
        self._load(scene)

    def reset(self, scene=None, **kwargs):
        """A new house in the same controller, as ai2thor's Controller.reset(scene=house)."""
        if not isinstance(scene, dict):
            raise ValueError("the fake Controller takes a ProcTHOR house dict as scene")
        self.resets += 1
        self._load(scene)
        return self.last_event

    def _load(self, scene):
        self.rooms = [r["floorPolygon"] for r in scene["rooms"]]
        self.objects = []
        for o in flatten(scene.get("objects", [])):
            self.objects.append(
                {
                    "objectId": o["id"],
                    "objectType": o["id"].split("|")[0],
                    "position": dict(o["position"]),
                    "axisAlignedBoundingBox": {"center": dict(o["position"])},
                }
            )
        c = self.rooms[0]
        self.x = snap(sum(p["x"] for p in c) / len(c), self.grid)
        self.z = snap(sum(p["z"] for p in c) / len(c), self.grid)
        self.yaw, self.horizon = 0.0, 0.0
        self.calls = 0
        self.last_event = self._event(True, "")

    def on_floor(self, x, z):
        return any(inside(r, x, z) for r in self.rooms)

    def _event(self, success, message):
        w, h = self.width, self.height
        base = int(round(self.x * 20)) * 7 + int(round(self.z * 20)) * 13 + int(self.yaw) + int(self.horizon)
        row = bytes((base + i) % 251 for i in range(3 * w))
        frame = Array(row * h, (h, w, 3), "uint8")
        depth = Array(struct.pack("<f", 1.5) * (w * h), (h, w), "float32")
        masks, boxes, colors = {}, {}, {}
        seg = bytearray(3 * w * h)
        for k, o in enumerate(self.objects):
            p = o["position"]
            dx, dz = p["x"] - self.x, p["z"] - self.z
            d = math.hypot(dx, dz)
            off = (math.degrees(math.atan2(dx, dz)) - self.yaw + 180) % 360 - 180
            if d < 4 and abs(off) < 45:
                col = int((off + 45) / 90 * (w - 1))
                box = (max(0, col - 5), h // 3, min(w - 1, col + 5), h // 2)
                boxes[o["objectId"]] = box
                color = (k + 1, 7, 9)
                colors[color] = o["objectId"]
                # Painted in object order; the mask's count is the whole box's area.
                for y in range(box[1], box[3] + 1):
                    seg[3 * (y * w + box[0]) : 3 * (y * w + box[2] + 1)] = bytes(color) * (box[2] - box[0] + 1)
                n = (box[2] - box[0] + 1) * (box[3] - box[1] + 1)
                masks[o["objectId"]] = Array(b"", (h, w), "bool", n)
        metadata = {
            "lastActionSuccess": success,
            "errorMessage": message,
            "agent": {
                "position": {"x": self.x, "y": 0.9, "z": self.z},
                "rotation": {"x": 0.0, "y": self.yaw, "z": 0.0},
                "cameraHorizon": self.horizon,
            },
            "cameraPosition": {"x": self.x, "y": 1.576, "z": self.z},
            "objects": [dict(o) for o in self.objects],
        }
        colors[(0, 0, 0)] = "background"
        seg_frame = Array(bytes(seg), (h, w, 3), "uint8")
        self.last_event = Event(metadata, frame, depth, masks, boxes, seg_frame, colors)
        return self.last_event

    def step(self, action=None, **kwargs):
        self.calls += 1
        if str(self.calls) == os.environ.get("FAKE_THOR_DIE_AT"):
            print("fake ai2thor: dying as asked", file=sys.stderr)
            sys.stderr.flush()
            os._exit(7)
        if str(self.calls) == os.environ.get("FAKE_THOR_HANG_AT"):
            time.sleep(3600)
        if action == "TeleportFull":
            x, z = kwargs["x"], kwargs["z"]
            if not self.on_floor(x, z):
                return self._event(False, f"({x}, {z}) is not on the floor")
            self.x, self.z = snap(x, self.grid), snap(z, self.grid)
            self.yaw = kwargs["rotation"]["y"] % 360
            self.horizon = kwargs["horizon"]
            return self._event(True, "")
        if action == "MoveAhead":
            m = kwargs.get("moveMagnitude", self.grid)
            a = math.radians(self.yaw)
            # The move is snapped, then added: a move and its reverse cancel (ddn's lattice).
            x = self.x + snap(m * math.sin(a), self.grid)
            z = self.z + snap(m * math.cos(a), self.grid)
            if not self.on_floor(x, z):
                return self._event(False, "blocked")
            self.x, self.z = x, z
            return self._event(True, "")
        if action in ("RotateLeft", "RotateRight"):
            d = kwargs.get("degrees", 90)
            self.yaw = (self.yaw + (d if action == "RotateRight" else -d)) % 360
            return self._event(True, "")
        if action in ("LookUp", "LookDown"):
            h = self.horizon + (-1 if action == "LookUp" else 1) * kwargs.get("degrees", 30)
            if h < -30 or h > 60:
                return self._event(False, "horizon limit")
            self.horizon = h
            return self._event(True, "")
        if action in ("Done", "Pass"):
            return self._event(True, "")
        return self._event(False, f"unknown action {action}")

    def stop(self):
        pass
