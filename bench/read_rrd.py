#!/usr/bin/env python3
"""Reads a rerun recording that `pvmap map --rerun FILE.rrd` saved back with rerun-sdk (PyPI,
the viewer's own package) and checks it against the run's report.json.

    bench/.venv/bin/python bench/read_rrd.py RUN/run.rrd --run RUN [--image-every N] [--frames EXPORT]

Prints each entity with its archetype, rows and frame range, then checks: every entity pvmap
logs is there; one colour and one depth image per N-th frame pushed (report.json `frames`); one
camera pose per tracked frame; one label image per segmented keyframe; the map's points (as
many as report.json's voxels) and mesh (as many vertices as its mesh) once; the annotation
context holds the map's label set. With `--frames EXPORT` (the same sequence as `pvmap export SEQ --out
EXPORT` writes it: the frames as pvmap loads them) it also decodes the first, middle and last frames' images
from the recording at full size and compares them with the exported ones: depth to the millimetre (the
recording's unit) with the same pixels valid, colour by PSNR (the recording's JPEG). Exits 1 on any mismatch. Needs rerun-sdk==0.36.3 (the
version of pvmap's `re_sdk`).
"""

import argparse
import io
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pyarrow as pa
from PIL import Image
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


def frame_images(batches: list[pa.RecordBatch], component: str) -> dict[int, bytes]:
    """The `frame` index and the bytes of `component` (a blob or image buffer) of every row."""
    out = {}
    for batch in batches:
        names = [n for n in batch.schema.names if n.endswith(component)]
        if not names or "frame" not in batch.schema.names:
            continue
        frames = batch.column("frame").to_pylist()
        for f, value in zip(frames, batch.column(names[0]).to_pylist()):
            if f is not None and value:
                out[f] = bytes(value[0])
    return out


def compare_frames(batches, export: Path, failures: list[str]) -> None:
    """The recording's colour and depth of three frames against `export`'s files."""
    def listed(name):
        lines = (export / name).read_text().splitlines()
        return [l.split()[1] for l in lines if l.strip() and not l.startswith("#")]

    rgb_files, depth_files = listed("rgb.txt"), listed("depth.txt")
    factor = 5000.0
    for line in (export / "camera.toml").read_text().splitlines():
        if line.startswith("depth_factor"):
            factor = float(line.split("=")[1])
    colour = frame_images(batches["/world/camera/image/rgb"], "EncodedImage:blob")
    depth = frame_images(batches["/world/camera/image/depth"], "DepthImage:buffer")
    n = len(rgb_files)
    for i in sorted({0, n // 2, n - 1}):
        if i not in colour or i not in depth:
            failures.append(f"frame {i}: no images in the recording")
            continue
        want_rgb = np.asarray(Image.open(export / rgb_files[i]).convert("RGB"), dtype=np.float64)
        got_rgb = np.asarray(Image.open(io.BytesIO(colour[i])).convert("RGB"), dtype=np.float64)
        want_m = np.asarray(Image.open(export / depth_files[i]), dtype=np.float64) / factor
        got_m = np.frombuffer(depth[i], dtype="<u2").astype(np.float64).reshape(want_m.shape) / 1000.0
        if got_rgb.shape != want_rgb.shape:
            failures.append(f"frame {i}: colour {got_rgb.shape} against {want_rgb.shape}")
            continue
        mse = np.mean((got_rgb - want_rgb) ** 2)
        psnr = 10 * np.log10(255.0**2 / max(mse, 1e-12))
        valid_got, valid_want = got_m > 0, want_m > 0
        same_valid = np.array_equal(valid_got, valid_want)
        both = valid_got & valid_want
        err_mm = np.abs(got_m[both] - want_m[both]).max() * 1e3 if both.any() else 0.0
        print(
            f"frame {i}: {want_rgb.shape[1]}x{want_rgb.shape[0]} colour PSNR {psnr:.1f} dB, "
            f"depth {both.sum()} valid pixels, same mask {same_valid}, max difference {err_mm:.2f} mm"
        )
        if psnr < 30.0:
            failures.append(f"frame {i}: colour PSNR {psnr:.1f} dB < 30")
        if not same_valid or err_mm > 0.5 + 1e3 / factor:
            failures.append(f"frame {i}: depth differs ({err_mm:.2f} mm, same mask {same_valid})")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("rrd", type=Path)
    parser.add_argument("--run", type=Path, help="the run's output folder (report.json)")
    parser.add_argument("--image-every", type=int, default=1)
    parser.add_argument("--frames", type=Path, help="`pvmap export` of the same sequence")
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
    if args.frames:
        compare_frames(batches, args.frames, failures)
    for f in failures:
        print(f"MISMATCH {f}")
    print("ok" if not failures else f"{len(failures)} mismatches")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
