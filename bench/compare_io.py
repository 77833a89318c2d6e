"""Read + decode an RGB-D pair and back-project it: pvmap against Open3D and OpenCV.

The same colour and depth files, the same intrinsics and depth factor, the same number of
repeats; medians in milliseconds and the ratio pvmap/peer (below 1: pvmap is faster).
"""
import argparse
import statistics
import subprocess
import time

import cv2
import numpy as np
import open3d as o3d
import cpuinfo  # noqa: E402  (bench/cpuinfo.py)


def median_ms(fn, repeats):
    fn()  # warm up
    samples = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - t)
    return 1e3 * statistics.median(samples)


def first_pair(sequence):
    """The first associated pair of the sequence, as pvmap itself sees it."""
    import os
    rgb = [l.split() for l in open(os.path.join(sequence, "rgb.txt")) if l.strip() and not l.startswith("#")]
    depth = [l.split() for l in open(os.path.join(sequence, "depth.txt")) if l.strip() and not l.startswith("#")]
    return os.path.join(sequence, rgb[0][1]), os.path.join(sequence, depth[0][1])


def pvmap_figures(binary, sequence, repeats):
    out = subprocess.run([binary, "bench", "io", sequence, "--repeats", str(repeats)],
                         check=True, capture_output=True, text=True).stdout
    figures = {}
    for line in out.splitlines():
        parts = line.split()
        if parts and parts[0].endswith("_ms_median"):
            figures[parts[0]] = float(parts[1])
    info = subprocess.run([binary, "info", sequence], check=True, capture_output=True, text=True).stdout
    intr = next(l for l in info.splitlines() if l.startswith("intrinsics")).split()
    fx, fy, cx, cy = (float(intr[i]) for i in (2, 4, 6, 8))
    factor = float(next(l for l in info.splitlines() if l.startswith("depth factor")).split()[2])
    return figures, (fx, fy, cx, cy), factor


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--pvmap", required=True)
    ap.add_argument("--sequence", required=True)
    ap.add_argument("--repeats", type=int, default=50)
    args = ap.parse_args()
    print(cpuinfo.describe(), flush=True)

    figures, (fx, fy, cx, cy), factor = pvmap_figures(args.pvmap, args.sequence, args.repeats)
    rgb_path, depth_path = first_pair(args.sequence)

    def o3d_read():
        return o3d.io.read_image(rgb_path), o3d.io.read_image(depth_path)

    def cv_read():
        return cv2.imread(rgb_path, cv2.IMREAD_COLOR), cv2.imread(depth_path, cv2.IMREAD_UNCHANGED)

    color, depth = o3d_read()
    h, w = np.asarray(depth).shape
    intrinsic = o3d.camera.PinholeCameraIntrinsic(w, h, fx, fy, cx, cy)

    def o3d_project():
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            color, depth, depth_scale=factor, depth_trunc=1e9, convert_rgb_to_intensity=False)
        return o3d.geometry.PointCloud.create_from_rgbd_image(rgbd, intrinsic)

    _, d = cv_read()
    us, vs = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))

    def numpy_project():
        z = d.astype(np.float32) / factor
        valid = z > 0
        return np.stack([(us[valid] - cx) * z[valid] / fx, (vs[valid] - cy) * z[valid] / fy, z[valid]], axis=1)

    rows = [
        ("read_decode_ms_median", figures["read_decode_ms_median"], "open3d", median_ms(o3d_read, args.repeats)),
        ("read_decode_ms_median", figures["read_decode_ms_median"], "opencv", median_ms(cv_read, args.repeats)),
        ("back_project_ms_median", figures["back_project_ms_median"], "open3d (coloured)", median_ms(o3d_project, args.repeats)),
        ("back_project_ms_median", figures["back_project_ms_median"], "numpy (positions)", median_ms(numpy_project, args.repeats)),
    ]
    print(f"sequence {args.sequence}: {w}x{h}, {args.repeats} repeats, open3d {o3d.__version__}, opencv {cv2.__version__}")
    print(f"{'figure':<26}{'pvmap':>10}  {'peer':<20}{'peer ms':>10}{'pvmap/peer':>12}")
    for name, ours, peer, theirs in rows:
        print(f"{name:<26}{ours:>10.3f}  {peer:<20}{theirs:>10.3f}{ours / theirs:>12.2f}")


if __name__ == "__main__":
    main()
