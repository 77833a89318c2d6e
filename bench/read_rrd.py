#!/usr/bin/env python3
"""Reads a rerun recording that `pvmap map --rerun FILE.rrd` saved back with rerun-sdk (PyPI,
the viewer's own package) and checks it against the run's report.json.

    bench/.venv/bin/python bench/read_rrd.py RUN/run.rrd --run RUN [--image-every N]

Prints each entity with its archetype, rows and frame range, then checks: every entity pvmap
logs is there; one colour and one depth image per N-th frame pushed (report.json `frames`); one
camera pose per tracked frame; one label image per segmented keyframe; the map's points (as
many as report.json's voxels) and mesh (as many vertices as its mesh) once; the annotation
context holds the map's label set. Exits 1 on any mismatch. Needs rerun-sdk==0.36.3 (the
version of pvmap's `re_sdk`).
"""

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

import pyarrow as pa
import rerun as rr
from rerun.experimental import RrdReader

ENTITIES = [
    "/world",
    "/world/camera",
    "/world/camera/image",
    "/world/camera/image/rgb",
    "/world/camera/image/depth",
    "/world/camera/image/labels",
    "/world/trajectory",
    "/world/keyframes",
    "/world/map/points",
    "/world/map/mesh",
    "/log",
]


def instances(batches: list[pa.RecordBatch], suffix: str, nested: bool = False) -> int:
    """Instances of the last row holding the column whose name ends with `suffix` (a list
    column), over an entity's chunks in order; `nested`: the length of that row's one instance,
    itself a list (an annotation context). -1 where no chunk has the column."""
    for batch in reversed(batches):
        for name in batch.schema.names:
            if name.endswith(suffix):
                column = batch.column(name)
                value = column[len(column) - 1].as_py()
                if value is None:
                    return 0
                if nested:
                    return len(value[0]) if len(value) == 1 else -1
                return len(value)
    return -1


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("rrd", type=Path)
    parser.add_argument("--run", type=Path, help="the run's output folder (report.json)")
    parser.add_argument("--image-every", type=int, default=1)
    args = parser.parse_args()

    reader = RrdReader(args.rrd)
    recordings = reader.recordings()
    rows = defaultdict(int)
    static_rows = defaultdict(int)
    frames = {}
    archetypes = defaultdict(set)
    batches = defaultdict(list)
    for chunk in reader.stream():
        entity = chunk.entity_path
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            if ":" in name and not name.startswith("rerun."):
                archetypes[entity].add(name.split(":")[0])
        batches[entity].append(batch)
        if chunk.is_static:
            static_rows[entity] += chunk.num_rows
            continue
        rows[entity] += chunk.num_rows
        if "frame" in batch.schema.names:
            values = [v for v in batch.column("frame").to_pylist() if v is not None]
            if values:
                lo, hi = frames.get(entity, (min(values), max(values)))
                frames[entity] = (min(lo, min(values)), max(hi, max(values)))

    print(f"{args.rrd}: {len(recordings)} recording(s), rerun-sdk {rr.__version__}")
    print(f"{'entity':32} {'archetype':28} {'rows':>6} {'static':>6}  frames")
    for entity in sorted(set(rows) | set(static_rows)):
        kinds = ",".join(sorted(archetypes[entity])) or "-"
        span = frames.get(entity)
        span = f"{span[0]}..{span[1]}" if span else "-"
        print(f"{entity:32} {kinds:28} {rows[entity]:6} {static_rows[entity]:6}  {span}")

    failures = []
    for entity in ENTITIES:
        if rows[entity] + static_rows[entity] == 0:
            failures.append(f"{entity} missing")
    if args.run:
        report = json.loads((args.run / "report.json").read_text())
        pushed = report["summary"]["frames"]
        images = len(range(0, pushed, args.image_every))
        expect = {
            "/world/camera/image/rgb": images,
            "/world/camera/image/depth": images,
            "/world/camera": report["summary"]["tracked"],
            "/world/camera/image/labels": report["segmentation"]["segmented_keyframes"],
            "/world/map/points": 1,
            "/world/map/mesh": 1,
        }
        for entity, n in expect.items():
            if rows[entity] != n:
                failures.append(f"{entity}: {rows[entity]} rows, expected {n}")
        points = instances(batches["/world/map/points"], "Points3D:positions")
        if points != report["map"]["voxels"]:
            failures.append(f"map points: {points}, report.json voxels {report['map']['voxels']}")
        mesh = report["map"].get("mesh")
        if mesh:
            vertices = instances(batches["/world/map/mesh"], "Mesh3D:vertex_positions")
            if vertices != mesh["vertices"]:
                failures.append(f"mesh vertices: {vertices}, report.json {mesh['vertices']}")
        classes = instances(batches["/world"], "AnnotationContext:context", nested=True)
        if classes != len(report["map"]["label_names"]):
            failures.append(f"annotation context: {classes} classes, map {len(report['map']['label_names'])}")
        print(
            f"frames {pushed} (images of {images}), tracked {report['summary']['tracked']}, "
            f"segmented keyframes {report['segmentation']['segmented_keyframes']}, "
            f"map points {points}, classes {classes}"
        )
    for f in failures:
        print(f"MISMATCH {f}")
    print("ok" if not failures else f"{len(failures)} mismatches")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
