"""Semantic mesh: pvmap's TSDF mesh against Open3D's VoxelBlockGrid TSDF, on the same frames and poses.

`pvmap synth` renders the built-in living room (every frame with depth noise, exact poses, and
`gt_cloud.ply`, its visible surfaces sampled every 5 mm with their labels); `pvmap map` maps it
(oracle labels) and writes `mesh.ply`; `pvmap mesh RUN` rebuilds the mesh and times its
integration. Open3D integrates the frames of pvmap's keyframes (keyframes.tum: pvmap's own
poses) at the same voxel size and truncation, and extracts its mesh from every voxel seen at least
once (its default wants three frames; pvmap meshes every observed voxel). Both meshes are sampled
uniformly (the same number of points) and scored against the ground-truth points that pvmap's
map observed (within 5 cm of a voxel of map.ply), as a reconstruction benchmark does:
accuracy (mean distance mesh → truth), completeness (truth → mesh), Chamfer (their mean), and
precision / recall / F-score at 1 and 2 cm. Then the labels of pvmap's mesh vertices against
the nearest ground-truth point's: 3D mIoU over the classes present. Finally Open3D reads
`mesh.ply` back and its vertex and triangle counts are checked against pvmap's report.
"""
import argparse
import json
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
from compare_map import quat_to_matrix, tum_lines  # noqa: E402  (bench/compare_map.py)


def read_ply_vertices(path):
    """The vertex element of a binary little-endian PLY as a dict of numpy arrays."""
    with open(path, "rb") as f:
        data = f.read()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    types = {"float": "<f4", "double": "<f8", "uchar": "u1", "char": "i1", "ushort": "<u2",
             "short": "<i2", "uint": "<u4", "int": "<i4"}
    fields, count, in_vertex = [], 0, False
    for line in header:
        parts = line.split()
        if parts[:1] == ["element"]:
            in_vertex = parts[1] == "vertex"
            if in_vertex:
                count = int(parts[2])
        elif parts[:1] == ["property"] and in_vertex:
            fields.append((parts[2], types[parts[1]]))
    assert "binary_little_endian" in header[1], path
    vertices = np.frombuffer(data, dtype=np.dtype(fields), count=count, offset=end)
    return {name: vertices[name] for name, _ in fields}


def xyz(v):
    return np.stack([v["x"], v["y"], v["z"]], axis=1).astype(np.float64)


def distances(points, to):
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(to))
    return np.asarray(cloud.compute_point_cloud_distance(target))


def scores(samples, truth_all, truth_observed):
    to_truth = distances(samples, truth_all)
    to_mesh = distances(truth_observed, samples)
    out = {"accuracy_cm": 100 * to_truth.mean(), "completeness_cm": 100 * to_mesh.mean()}
    out["chamfer_cm"] = (out["accuracy_cm"] + out["completeness_cm"]) / 2
    for tau in (0.01, 0.02):
        p, r = (to_truth < tau).mean(), (to_mesh < tau).mean()
        out[f"precision@{int(tau * 100)}cm"] = p
        out[f"recall@{int(tau * 100)}cm"] = r
        out[f"fscore@{int(tau * 100)}cm"] = 2 * p * r / max(p + r, 1e-12)
    return out


def sample(mesh, n, seed=7):
    o3d.utility.random.seed(seed)
    return np.asarray(mesh.sample_points_uniformly(number_of_points=n).points)


def open3d_mesh(seq, stamps, poses, voxel_size, truncation_voxels, depth_max):
    rgb = {float(l[0]): l[1] for l in tum_lines(os.path.join(seq, "rgb.txt"))}
    depth = {float(l[0]): l[1] for l in tum_lines(os.path.join(seq, "depth.txt"))}
    camera = open(os.path.join(seq, "camera.toml")).read() if os.path.exists(os.path.join(seq, "camera.toml")) else ""
    k = {n: float(re.search(rf"\b{n}\s*=\s*([0-9.eE+-]+)", camera).group(1)) if re.search(rf"\b{n}\s*=", camera) else d
         for n, d in (("fx", 525.0), ("fy", 525.0), ("cx", 319.5), ("cy", 239.5))}
    intrinsic = o3c.Tensor([[k["fx"], 0, k["cx"]], [0, k["fy"], k["cy"]], [0, 0, 1]], o3c.float64)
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
    for stamp, world_from_camera in zip(stamps, poses):
        key = min(depth, key=lambda s: abs(s - stamp))
        ckey = min(rgb, key=lambda s: abs(s - stamp))
        d = o3d.t.io.read_image(os.path.join(seq, depth[key])).to(device)
        c = o3d.t.io.read_image(os.path.join(seq, rgb[ckey])).to(device)
        extrinsic = o3c.Tensor(np.linalg.inv(world_from_camera), o3c.float64)
        start = time.perf_counter()
        blocks = vbg.compute_unique_block_coordinates(d, intrinsic, extrinsic, 5000.0, depth_max,
                                                      truncation_voxels)
        vbg.integrate(blocks, d, c, intrinsic, extrinsic, 5000.0, depth_max, truncation_voxels)
        times.append(time.perf_counter() - start)
    start = time.perf_counter()
    # Open3D's default keeps voxels seen by 3 frames or more; pvmap meshes every voxel observed
    # (weight ≥ 1 pixel), so Open3D is asked for every voxel seen once.
    mesh = vbg.extract_triangle_mesh(weight_threshold=1.0).to_legacy()
    extract_s = time.perf_counter() - start
    return mesh, 1e3 * statistics.median(times), 1e3 * sum(times), 1e3 * extract_s


def miou(predicted, truth):
    classes = sorted(set(truth.tolist()) | set(predicted.tolist()))
    ious = []
    for c in classes:
        inter = np.sum((predicted == c) & (truth == c))
        union = np.sum((predicted == c) | (truth == c))
        if np.sum(truth == c) > 0 and union > 0:
            ious.append(inter / union)
    return float(np.mean(ious)), len(ious)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--pvmap", required=True)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--samples", type=int, default=400000)
    args = ap.parse_args()
    print(cpuinfo.describe(), flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        seq, run = os.path.join(tmp, "seq"), os.path.join(tmp, "run")
        subprocess.run([args.pvmap, "synth", "--frames", str(args.frames), "--gt-spacing-m", "0.005", "--out", seq],
                       check=True, capture_output=True)
        subprocess.run([args.pvmap, "map", seq, "--out", run], check=True, capture_output=True)
        report = json.load(open(os.path.join(run, "report.json")))
        mesh_report = report["map"]["mesh"]
        out = subprocess.run([args.pvmap, "mesh", run, "--out", os.path.join(tmp, "again.ply")],
                             check=True, capture_output=True, text=True).stdout.strip()
        print("pvmap mesh:", out)
        integrate = re.search(r"integrating (\d+) kept keyframes ([0-9.]+) ms \(([0-9.]+) ms a keyframe", out)
        kept, pv_total_ms, pv_ms = int(integrate.group(1)), float(integrate.group(2)), float(integrate.group(3))
        pv_extract_ms = float(re.search(r"marching cubes ([0-9.]+) ms", out).group(1))
        keyframes = tum_lines(os.path.join(run, "keyframes.tum"))
        stamps = [float(l[0]) for l in keyframes]
        poses = [quat_to_matrix([float(v) for v in l[1:4]], [float(v) for v in l[4:8]]) for l in keyframes]
        voxel = mesh_report["voxel_size_m"]
        trunc = mesh_report["truncation_voxels"]
        peer, o3d_ms, o3d_total_ms, o3d_extract_ms = open3d_mesh(seq, stamps, poses, voxel, trunc, 4.0)

        gt = read_ply_vertices(os.path.join(seq, "gt_cloud.ply"))
        truth = xyz(gt)
        voxels = xyz(read_ply_vertices(os.path.join(run, "map.ply")))
        observed = truth[distances(truth, voxels) < 0.05]
        ours = o3d.io.read_triangle_mesh(os.path.join(run, "mesh.ply"))
        assert len(ours.vertices) == mesh_report["vertices"], (len(ours.vertices), mesh_report)
        assert len(ours.triangles) == mesh_report["triangles"], (len(ours.triangles), mesh_report)
        print(f"open3d.io.read_triangle_mesh(mesh.ply): {len(ours.vertices)} vertices, {len(ours.triangles)} "
              f"triangles (= pvmap's report), {os.path.getsize(os.path.join(run, 'mesh.ply')) / 1e6:.1f} MB")
        print(f"{args.frames} frames, {len(keyframes)} keyframes (pvmap integrated {kept}); voxel {voxel} m, "
              f"truncation {trunc} voxels; ground truth {len(truth)} points, {len(observed)} observed by the map")
        rows = {
            "pvmap": (scores(sample(ours, args.samples), truth, observed), len(ours.triangles), pv_ms, pv_total_ms,
                      pv_extract_ms),
            "open3d VoxelBlockGrid": (scores(sample(peer, args.samples), truth, observed), len(peer.triangles),
                                      o3d_ms, o3d_total_ms, o3d_extract_ms),
        }
        keys = ["accuracy_cm", "completeness_cm", "chamfer_cm", "precision@1cm", "recall@1cm", "fscore@1cm",
                "precision@2cm", "recall@2cm", "fscore@2cm"]
        print(f"{'':<24}{'triangles':>10}" + "".join(f"{k:>16}" for k in keys)
              + f"{'ms/keyframe':>13}{'total ms':>10}{'extract ms':>12}")
        for name, (s, tris, ms, total, extract) in rows.items():
            print(f"{name:<24}{tris:>10}" + "".join(f"{s[k]:>16.4f}" for k in keys)
                  + f"{ms:>13.2f}{total:>10.1f}{extract:>12.1f}")
        print(f"integration per keyframe pvmap/open3d: {pv_ms / (o3d_total_ms / len(keyframes)):.2f} (each one's total "
              f"over the keyframes divided by their number)")
        v = read_ply_vertices(os.path.join(run, "mesh.ply"))
        labelled = v["label"] != 65535
        tree = o3d.geometry.KDTreeFlann(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(truth)))
        points = xyz(v)[labelled]
        nearest = np.array([tree.search_knn_vector_3d(p, 1)[1][0] for p in points])
        m, present = miou(v["label"][labelled].astype(int), gt["label"][nearest].astype(int))
        print(f"mesh vertex labels against the nearest ground-truth point: 3D mIoU {100 * m:.1f} % over "
              f"{present} classes present ({labelled.sum()} of {len(labelled)} vertices labelled)")


if __name__ == "__main__":
    main()
