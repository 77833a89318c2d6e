"""RGB-D odometry: pvmap's front end against Open3D's on the same frames, and pvmap's full SLAM.

For each sequence (any folder pvmap reads: TUM, Redwood, 3DMatch / 7-Scenes, ScanNet), three
odometry runs without loop closure, then pvmap's full SLAM on the same frames. A folder that is not a TUM folder with
camera.toml is first written as one by `pvmap export` (the frames as pvmap loads them: colour
registered into the depth camera, distortion removed), which Open3D then reads, so both see the
same frames:

- pvmap: `pvmap bench track --sequence DIR` (features + RANSAC + refinement + dense ICP, one
  thread), its own ATE/RPE and median tracking time per frame;
- Open3D legacy: `compute_rgbd_odometry` with the hybrid (photometric + geometric) term;
- Open3D tensor: `t.pipelines.odometry.rgbd_odometry_multi_scale`, hybrid, 3 scales;
- pvmap SLAM: `pvmap map DIR --segmenter none` (keyframes, loop closures, the certified pose
  graph, the map on the worker), as a user runs it; its time column is `push` (tracking and
  queueing keyframes) per frame, and the row also gives the whole run's frames/s.

Open3D's poses are chained frame to frame and written as TUM files, then scored by
`pvmap eval` against the same ground truth, so all three use one ATE/RPE implementation (which
matches evo, see tests/trajectory_eval.rs). Times are wall milliseconds per frame of the
odometry call alone (image decoding excluded), medians, with Open3D limited to one thread too.
"""
import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
import numpy as np  # noqa: E402
import open3d as o3d  # noqa: E402
import cpuinfo  # noqa: E402  (bench/cpuinfo.py)


def read_list(path):
    rows = []
    for line in Path(path).read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            t, f = line.split()[:2]
            rows.append((float(t), f))
    return rows


def camera(seq):
    cfg = tomllib.loads((seq / "camera.toml").read_text())
    cam = cfg.get("camera", cfg)
    return cam


def associate(rgb, depth, max_dt=0.02):
    out = []
    for t, f in rgb:
        best = min(depth, key=lambda d: abs(d[0] - t))
        if abs(best[0] - t) <= max_dt:
            out.append((t, f, best[1]))
    return out


def quaternion(m):
    # Shepperd's method; returns x, y, z, w.
    r = m[:3, :3]
    tr = np.trace(r)
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        w, x, y, z = 0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2]) * 2
        w, x, y, z = (r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s
    elif r[1, 1] > r[2, 2]:
        s = np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2]) * 2
        w, x, y, z = (r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s
    else:
        s = np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1]) * 2
        w, x, y, z = (r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s
    return x, y, z, w


def write_tum(path, stamps, poses):
    with open(path, "w") as f:
        for t, m in zip(stamps, poses):
            x, y, z, w = quaternion(m)
            p = m[:3, 3]
            f.write(f"{t:.6f} {p[0]:.6f} {p[1]:.6f} {p[2]:.6f} {x:.9f} {y:.9f} {z:.9f} {w:.9f}\n")


def run_open3d(seq, frames, cam, depth_scale, variant):
    w, h = int(cam["width"]), int(cam["height"])
    fx, fy, cx, cy = (float(cam[k]) for k in ("fx", "fy", "cx", "cy"))
    intrinsic = o3d.camera.PinholeCameraIntrinsic(w, h, fx, fy, cx, cy)
    k = o3d.core.Tensor([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], o3d.core.Dtype.Float64)
    world_from_camera = [np.eye(4)]
    times = []
    previous = None
    failures = 0
    for _, rgb_file, depth_file in frames:
        if variant == "legacy":
            color = o3d.io.read_image(str(seq / rgb_file))
            depth = o3d.io.read_image(str(seq / depth_file))
            current = o3d.geometry.RGBDImage.create_from_color_and_depth(
                color, depth, depth_scale=depth_scale, depth_trunc=4.0, convert_rgb_to_intensity=True)
        else:
            current = o3d.t.geometry.RGBDImage(
                o3d.t.io.read_image(str(seq / rgb_file)), o3d.t.io.read_image(str(seq / depth_file)))
        if previous is not None:
            start = time.perf_counter()
            if variant == "legacy":
                ok, trans, _ = o3d.pipelines.odometry.compute_rgbd_odometry(
                    previous, current, intrinsic, np.eye(4),
                    o3d.pipelines.odometry.RGBDOdometryJacobianFromHybridTerm(),
                    o3d.pipelines.odometry.OdometryOption())
            else:
                result = o3d.t.pipelines.odometry.rgbd_odometry_multi_scale(
                    previous, current, k, o3d.core.Tensor(np.eye(4)), depth_scale, 4.0,
                    [o3d.t.pipelines.odometry.OdometryConvergenceCriteria(i) for i in (6, 3, 1)],
                    o3d.t.pipelines.odometry.Method.Hybrid)
                trans = result.transformation.numpy()
                ok = result.fitness > 0
            times.append(time.perf_counter() - start)
            if not ok:
                failures += 1
                trans = np.eye(4)
            # trans maps points of the previous camera into the current one.
            world_from_camera.append(world_from_camera[-1] @ np.linalg.inv(trans))
        previous = current
    return world_from_camera, times, failures


def evaluate(pvmap, stamps, poses, gt):
    with tempfile.TemporaryDirectory() as d:
        write_tum(Path(d) / "trajectory.tum", stamps, poses)
        out = subprocess.run([pvmap, "eval", "--run", d, "--gt", str(gt)],
                             check=True, capture_output=True, text=True).stdout
    return json.loads(out)["trajectory"]


def run_slam(pvmap, seq, gt):
    """`pvmap map SEQ --segmenter none`, scored by `pvmap eval`: (score, report)."""
    with tempfile.TemporaryDirectory() as d:
        subprocess.run([pvmap, "map", str(seq), "--segmenter", "none", "--out", d], check=True,
                       capture_output=True, text=True)
        report = json.loads((Path(d) / "report.json").read_text())
        out = subprocess.run([pvmap, "eval", "--run", d, "--gt", str(gt)], check=True,
                             capture_output=True, text=True).stdout
    return json.loads(out)["trajectory"], report


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--pvmap", required=True)
    ap.add_argument("--frames", type=int, default=300, help="frames of each sequence to use")
    ap.add_argument("sequences", nargs="+")
    args = ap.parse_args()
    print(cpuinfo.describe(), flush=True)
    print(f"{'sequence / method':<34}{'ATE cm':>8}{'RPE cm':>8}{'ms/frame':>10}{'fail':>6}{'time ÷ pvmap':>15}")
    scratch = tempfile.TemporaryDirectory()
    for s in args.sequences:
        original = Path(s)
        seq = original
        if not ((seq / "rgb.txt").is_file() and (seq / "camera.toml").is_file()):
            seq = Path(scratch.name) / original.name
            subprocess.run([args.pvmap, "export", str(original), "--out", str(seq), "--frames",
                            str(args.frames)], check=True, capture_output=True, text=True)
        cam = camera(seq)
        depth_scale = float(cam.get("depth_factor", cam.get("depth_scale", 5000.0)))
        associated = associate(read_list(seq / "rgb.txt"), read_list(seq / "depth.txt"))
        frames = associated[: args.frames]
        # The SLAM run reads a folder: the first --frames frames only, where there are more.
        slam_seq = original
        if len(associated) > len(frames):
            slam_seq = Path(scratch.name) / (original.name + "-first")
            subprocess.run([args.pvmap, "export", str(original), "--out", str(slam_seq),
                            "--frames", str(len(frames))], check=True, capture_output=True,
                           text=True)
        stamps = [t for t, _, _ in frames]
        gt = seq / "groundtruth.txt"
        # pvmap on exactly these frames.
        out = subprocess.run([args.pvmap, "bench", "track", "--sequence", str(original), "--frames",
                              str(len(frames))], check=True, capture_output=True, text=True).stdout
        line = [l for l in out.splitlines() if " odometry:" in l][-1]
        ate = float(re.search(r"ATE_m ([0-9.]+)", line).group(1))
        rpe = re.search(r"RPE1s_median_m ([0-9.]+|n/a)", line).group(1)
        pv_ms = float(re.search(r"track_ms median ([0-9.]+)", line).group(1))
        name = original.name
        rpe_cm = f"{float(rpe) * 100:.2f}" if rpe != "n/a" else "n/a"
        print(f"{name + ' / pvmap':<34}{ate * 100:>8.2f}{rpe_cm:>8}{pv_ms:>10.2f}{0:>6}{1.0:>15.2f}")
        for variant in ("legacy", "tensor"):
            poses, times, failures = run_open3d(seq, frames, cam, depth_scale, variant)
            score = evaluate(args.pvmap, stamps, poses, gt)
            ms = statistics.median(times) * 1e3
            rpe_o = score.get("rpe_median_m")
            rpe_s = f"{rpe_o * 100:.2f}" if rpe_o is not None else "n/a"
            print(f"{name + ' / open3d ' + variant:<34}{score['ate_rmse_m'] * 100:>8.2f}{rpe_s:>8}"
                  f"{ms:>10.2f}{failures:>6}{ms / pv_ms:>15.2f}")
        score, report = run_slam(args.pvmap, slam_seq, gt)
        rpe_o = score.get("rpe_median_m")
        rpe_s = f"{rpe_o * 100:.2f}" if rpe_o is not None else "n/a"
        summary, push_ms = report["summary"], report["timing"]["push_ms_per_frame"]
        print(f"{name + ' / pvmap SLAM':<34}{score['ate_rmse_m'] * 100:>8.2f}{rpe_s:>8}"
              f"{push_ms:>10.2f}{summary['lost']:>6}{push_ms / pv_ms:>15.2f}"
              f"   ({summary['frames']} frames, {summary['keyframes']} keyframes, "
              f"{summary['loop_closures']} loop closures, {summary['frames_per_s']:.1f} frames/s)")
        sys.stdout.flush()


if __name__ == "__main__":
    main()
