"""PixelNet-VGG16 at 512×512 and VoxelNet at 16384 points: PyTorch on the CPU against pvmap,
same architecture, same weights, same inputs (issue #7's speed and equality check).

    bench/.venv/bin/python bench/compare_pvnet.py --pvmap target/release/pvmap [--threads 2]

PyTorch builds the mirrors in `bench/pvnet_torch.py` with seeded random weights and
non-trivial batch-norm statistics, saves them as PyTorch state dicts (`torch.save`), times its
own forward (inference mode, median of --repeats after a warm-up) and writes inputs and outputs;
`pvmap bench pvnet --torch DIR` imports the state dicts through pvmap's PyTorch reader, times
the same forwards and compares. Both run on --threads threads.
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import pvnet_torch as pt  # noqa: E402
import cpuinfo  # noqa: E402  (bench/cpuinfo.py)


def timed(repeats, f):
    f()
    samples = []
    for _ in range(repeats):
        t = time.perf_counter()
        out = f()
        samples.append(time.perf_counter() - t)
    return statistics.median(samples), out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--pvmap", default="target/release/pvmap")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--size", type=int, default=512, help="PixelNet input, square")
    ap.add_argument("--points", type=int, default=16384)
    ap.add_argument("--trunk", default="vgg16", choices=sorted(pt.TRUNKS))
    ap.add_argument("--out", help="folder to keep the exchange files in (default: a temporary one)")
    ap.add_argument("--no-burn", action="store_true", help="time pvmap's engine only, not burn's forward")
    ap.add_argument("--kernels", help="pvmap engine kernels: portable, avx2-fma, avx512 (default: the best)")
    args = ap.parse_args()
    print(cpuinfo.describe(), flush=True)
    torch.set_num_threads(args.threads)
    classes = 38
    pixel_meta = dict(trunk=args.trunk, classes=classes, context_channels=512, context_kernel=5,
                      context_layers=6, skip_channels=256, size=[args.size, args.size])
    voxel_meta = dict(classes=classes, local=[64, 64], global_=[64, 128, 1024],
                      head=[512, 256, 128], points=args.points)
    pixel = pt.randomise(pt.PixelNet(args.trunk, classes, 512, 5, 6, 256), seed=1)
    voxel = pt.randomise(pt.VoxelNet(classes, (64, 64), (64, 128, 1024), (512, 256, 128)), seed=2)
    g = torch.Generator().manual_seed(3)
    rgb = torch.randn(1, 3, args.size, args.size, generator=g)
    n = args.points
    xyz = torch.randn(1, 3, n, generator=g) * torch.tensor([1.0, 0.7, 0.5]).view(1, 3, 1) \
        + torch.tensor([0.0, 0.0, 2.0]).view(1, 3, 1)
    colour = torch.rand(1, 3, n, generator=g) - 0.5
    points = torch.cat([xyz, colour], 1)
    valid = (torch.rand(1, 1, n, generator=g) > 0.1).float()
    points = points * valid
    with torch.inference_mode():
        pixel_s, pixel_out = timed(args.repeats, lambda: pixel(rgb))
        voxel_s, voxel_out = timed(args.repeats, lambda: voxel(points, valid))

    work = args.out or tempfile.mkdtemp(prefix="pvmap_torch_")
    os.makedirs(work, exist_ok=True)
    torch.save(pixel.state_dict(), os.path.join(work, "pixelnet.pt"))
    torch.save(voxel.state_dict(), os.path.join(work, "voxelnet.pt"))
    for name, t in [("pixel_input", rgb), ("pixel_output", pixel_out), ("voxel_points", points),
                    ("voxel_valid", valid), ("voxel_output", voxel_out)]:
        t.contiguous().numpy().astype("<f4").tofile(os.path.join(work, name + ".f32"))
    voxel_meta["global"] = voxel_meta.pop("global_")
    with open(os.path.join(work, "meta.json"), "w") as f:
        json.dump(dict(pixel=pixel_meta, voxel=voxel_meta, repeats=args.repeats), f, indent=1)

    env = dict(os.environ, RAYON_NUM_THREADS=str(args.threads))
    command = [args.pvmap, "bench", "pvnet", "--torch", work]
    if args.no_burn:
        command.append("--no-burn")
    if args.kernels:
        command += ["--kernels", args.kernels]
    subprocess.run(command, check=True, env=env)
    with open(os.path.join(work, "pvmap.json")) as f:
        ours = json.load(f)
    print()
    print(f"{cpuinfo.describe()}; pvmap's engine on {ours['kernels']} kernels, faer GEMM {ours['faer_gemm']}; "
          f"PyTorch's CPU capability {torch.backends.cpu.get_cpu_capability()}")
    print(f"| network ({args.threads} threads, median of {args.repeats}) | PyTorch {torch.__version__} ms "
          f"| pvmap engine ms | engine ÷ PyTorch | burn flex ms | burn ÷ PyTorch "
          f"| max abs diff (engine / burn) | max abs output |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for name, key, ref in [(f"PixelNet-{args.trunk} {args.size}×{args.size}", "pixel", pixel_s),
                           (f"VoxelNet {n} points", "voxel", voxel_s)]:
        ms = ref * 1e3
        burn = ours[key + "_burn_ms"]
        burn_cols = (f"{burn:.1f} | {burn / ms:.2f}" if burn is not None else "— | —")
        burn_diff = ours[key + "_burn_max_abs_diff"]
        burn_diff = f"{burn_diff:.2e}" if burn_diff is not None else "—"
        print(f"| {name} | {ms:.1f} | {ours[key + '_ms']:.1f} | {ours[key + '_ms'] / ms:.2f} "
              f"| {burn_cols} | {ours[key + '_max_abs_diff']:.2e} / {burn_diff} "
              f"| {ours[key + '_max_abs_output']:.2f} |")


if __name__ == "__main__":
    main()
