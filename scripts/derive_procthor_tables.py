#!/usr/bin/env python3
"""Derives ddn-sim-bridge's compact ProcTHOR tables from ProcTHOR's databases.

Usage: python3 scripts/derive_procthor_tables.py [../shared/procthor-databases]

Writes, under ddn-sim-bridge/data/:
  assets.tsv       assetId, objectType, full extents x/y/z in metres (mm precision), split
  placement.tsv    per object type: room frequencies (0 never, 1 sometimes, 2 often; '-' n/a),
                   placement flags (corner/middle/edge/floor/wall/pickupable/structure/multiple)
  receptacles.tsv  receptacle type, object type, observed count, probability of appearing on it

The tables carry figures about household objects (sizes, frequencies), not the databases
themselves; the databases (Apache-2.0, allenai/procthor) stay outside the repository.
"""
import json
import os
import sys

src = sys.argv[1] if len(sys.argv) > 1 else os.path.join(os.path.dirname(__file__), "../../shared/procthor-databases")
out = os.path.join(os.path.dirname(__file__), "../ddn-sim-bridge/data")
os.makedirs(out, exist_ok=True)


def flag(v):
    return "-" if v is None else ("1" if v else "0")


def freq(v):
    return "-" if v is None else str(int(v))


assets = json.load(open(os.path.join(src, "asset-database.json")))
with open(os.path.join(out, "assets.tsv"), "w") as f:
    f.write("# assetId\tobjectType\tx\ty\tz\tsplit  (derived from ProcTHOR asset-database.json)\n")
    for t in sorted(assets):
        for a in sorted(assets[t], key=lambda a: a["assetId"]):
            b = a["boundingBox"]
            f.write(f"{a['assetId']}\t{a['objectType']}\t{b['x']:.3f}\t{b['y']:.3f}\t{b['z']:.3f}\t{a.get('split') or '-'}\n")

p = json.load(open(os.path.join(src, "placement-annotations.json")))
cols = ["inKitchens", "inLivingRooms", "inBedrooms", "inBathrooms"]
flags = ["inCorner", "inMiddle", "onEdge", "onFloor", "onWall", "isPickupable", "isStructure", "multiplePerRoom"]
with open(os.path.join(out, "placement.tsv"), "w") as f:
    f.write("# type\tkitchen\tliving\tbedroom\tbathroom\tcorner\tmiddle\tedge\tfloor\twall\tpickupable\tstructure\tmultiple  (derived from ProcTHOR placement-annotations.json)\n")
    for t in sorted(p["instances"]):
        row = [freq(p[c][t]) for c in cols] + [flag(p[c][t]) for c in flags]
        f.write(t + "\t" + "\t".join(row) + "\n")

r = json.load(open(os.path.join(src, "receptacles.json")))
with open(os.path.join(out, "receptacles.tsv"), "w") as f:
    f.write("# receptacle\tobject\tcount\tp  (derived from ProcTHOR receptacles.json)\n")
    for rec in sorted(r):
        for obj, v in sorted(r[rec].items()):
            f.write(f"{rec}\t{obj}\t{v['count']}\t{v['p']:.4f}\n")
print("wrote", out)
