"""Semantic-map integration: pvmap against Open3D's VoxelBlockGrid (geometry and colour only).

pvmap renders and integrates `keyframes` frames of the synthetic living-room loop (every 10th
frame) with 38-class oracle probabilities; Open3D integrates the same poses' frames from the
sequence `pvmap synth` writes (same scene, seed and path; the sensor noise is drawn per frame
index, so individual noise samples differ) at 1 cm and 2 cm. Medians per frame, and the ratio
pvmap/peer. Then Open3D reads pvmap's PLY export back.
"""
import argparse
import os
import re
import statistics
import subprocess
import tempfile
import time

import numpy as np
import open3d as o3d
import open3d.core as o3c
import cpuinfo  # noqa: E402  (bench/cpuinfo.py)


def tum_lines(path):
    return [l.split() for l in open(path) if l.strip() and not l.startswith("#")]


def quat_to_matrix(t, q):
    x, y, z, w = q
    r = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])
    m = np.eye(4)
    m[:3, :3] = r
    m[:3, 3] = t
    return m


def open3d_integrate(seq, keyframes, voxel_size):
    rgb = tum_lines(os.path.join(seq, "rgb.txt"))
    depth = tum_lines(os.path.join(seq, "depth.txt"))
    gt = tum_lines(os.path.join(seq, "groundtruth.txt"))
    intrinsic = o3c.Tensor([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]], o3c.float64)
    device = o3c.Device("CPU:0")
    vbg = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"),
        attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
        attr_channels=((1), (1), (3)),
        voxel_size=voxel_size,
        block_resolution=8,
        block_count=200000,
        device=device,
    )
    times = []
    for k in range(keyframes):
        i = 10 * k
        d = o3d.t.io.read_image(os.path.join(seq, depth[i][1])).to(device)
        c = o3d.t.io.read_image(os.path.join(seq, rgb[i][1])).to(device)
        g = [float(v) for v in gt[i][1:]]
        world_from_camera = quat_to_matrix(g[:3], g[3:])
        extrinsic = o3c.Tensor(np.linalg.inv(world_from_camera), o3c.float64)
        start = time.perf_counter()
        blocks = vbg.compute_unique_block_coordinates(d, intrinsic, extrinsic, 5000.0, 4.0)
        vbg.integrate(blocks, d, c, intrinsic, extrinsic, 5000.0, 4.0)
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--pvmap", required=True)
    ap.add_argument("--keyframes", type=int, default=60)
    args = ap.parse_args()
    print(cpuinfo.describe(), flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        seq = os.path.join(tmp, "seq")
        subprocess.run([args.pvmap, "synth", "--frames", str(10 * args.keyframes), "--gt-spacing-m", "0", "--out", seq],
                       check=True, capture_output=True)
        ply = os.path.join(tmp, "map.ply")
        out = subprocess.run([args.pvmap, "bench", "map", "--keyframes", str(args.keyframes), "--write-ply", ply],
                             check=True, capture_output=True, text=True).stdout
        print(out.strip())
        ours = {m.group(1): float(m.group(2)) for m in re.finditer(r"(\w+): integrate_ms_median ([0-9.]+)", out)}
        voxels = int(re.search(r"topk4: integrate_ms_median [0-9.]+ \(p90 [0-9.]+\); voxels (\d+)", out).group(1))
        peers = {f"open3d {int(v * 100)} cm": open3d_integrate(seq, args.keyframes, v) for v in (0.01, 0.02)}
        print(f"{'figure':<28}{'pvmap ms':>10}  {'peer':<16}{'peer ms':>10}{'pvmap/peer':>12}")
        for name, ms in ours.items():
            for peer, pm in peers.items():
                print(f"{'integrate ' + name:<28}{ms:>10.2f}  {peer:<16}{pm:>10.2f}{ms / pm:>12.2f}")
        cloud = o3d.io.read_point_cloud(ply)
        print(f"open3d.io.read_point_cloud(map.ply): {len(cloud.points)} points (map has {voxels} voxels), "
              f"colours {cloud.has_colors()}")


if __name__ == "__main__":
    main()
