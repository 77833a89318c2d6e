"""PixelNet-VGG16 at 512×512 and VoxelNet at 16384 points: PyTorch on the CPU against pvmap,
same architecture, same weights, same inputs (issue #7's speed and equality check).

    bench/.venv/bin/python bench/compare_pvnet.py --pvmap target/release/pvmap [--threads 2]

PyTorch builds the mirrors in `bench/pvnet_torch.py` with seeded random weights and
non-trivial batch-norm statistics, saves them as PyTorch state dicts (`torch.save`), times its
own forward (inference mode, median of --repeats after a warm-up) and writes inputs and outputs;
`pvmap bench pvnet --torch DIR` imports the state dicts through pvmap's PyTorch reader, times
the same forwards and compares. Both run on --threads threads, in --rounds rounds that
alternate PyTorch and pvmap (a shared machine's noise comes in spells; each side's figure is
the median over rounds, and the table gives the range of per-round ratios). The CPU model and
its vector extensions are printed first and beside the table (bench/cpuinfo.py), with the
kernels pvmap's engine and PyTorch chose.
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
    ap.add_argument("--rounds", type=int, default=3,
                    help="rounds of PyTorch then pvmap, alternating (burn in the first only)")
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
    work = args.out or tempfile.mkdtemp(prefix="pvmap_torch_")
    os.makedirs(work, exist_ok=True)
    env = dict(os.environ, RAYON_NUM_THREADS=str(args.threads))
    # Rounds alternate PyTorch and pvmap, so that both see the same spells of a shared
    # machine's noise; each side's figure is the median over rounds of its per-round median.
    rounds = []
    for r in range(max(1, args.rounds)):
        with torch.inference_mode():
            pixel_s, pixel_out = timed(args.repeats, lambda: pixel(rgb))
            voxel_s, voxel_out = timed(args.repeats, lambda: voxel(points, valid))
        if r == 0:
            torch.save(pixel.state_dict(), os.path.join(work, "pixelnet.pt"))
            torch.save(voxel.state_dict(), os.path.join(work, "voxelnet.pt"))
            for name, t in [("pixel_input", rgb), ("pixel_output", pixel_out), ("voxel_points", points),
                            ("voxel_valid", valid), ("voxel_output", voxel_out)]:
                t.contiguous().numpy().astype("<f4").tofile(os.path.join(work, name + ".f32"))
            voxel_meta["global"] = voxel_meta.pop("global_")
            with open(os.path.join(work, "meta.json"), "w") as f:
                json.dump(dict(pixel=pixel_meta, voxel=voxel_meta, repeats=args.repeats), f, indent=1)
        command = [args.pvmap, "bench", "pvnet", "--torch", work]
        # burn's forward (several times slower) is timed in the first round only.
        if args.no_burn or r > 0:
            command.append("--no-burn")
        if args.kernels:
            command += ["--kernels", args.kernels]
        subprocess.run(command, check=True, env=env)
        with open(os.path.join(work, "pvmap.json")) as f:
            ours = json.load(f)
        rounds.append((pixel_s * 1e3, voxel_s * 1e3, ours))
        print(f"round {r + 1}: PixelNet PyTorch {pixel_s * 1e3:.1f} ms, pvmap {ours['pixel_ms']:.1f} ms "
              f"({ours['pixel_ms'] / (pixel_s * 1e3):.2f}x); VoxelNet PyTorch {voxel_s * 1e3:.1f} ms, "
              f"pvmap {ours['voxel_ms']:.1f} ms ({ours['voxel_ms'] / (voxel_s * 1e3):.2f}x)", flush=True)
    first = rounds[0][2]
    print()
    print(f"{cpuinfo.describe()}; pvmap's engine on {first['kernels']} kernels, faer GEMM {first['faer_gemm']}; "
          f"PyTorch's CPU capability {torch.backends.cpu.get_cpu_capability()}")
    print(f"| network ({args.threads} threads, median of {args.repeats}, median of {len(rounds)} rounds) "
          f"| PyTorch {torch.__version__} ms | pvmap engine ms | engine ÷ PyTorch (rounds) | burn flex ms "
          f"| burn ÷ PyTorch | max abs diff (engine / burn) | max abs output |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for index, (name, key) in enumerate([(f"PixelNet-{args.trunk} {args.size}×{args.size}", "pixel"),
                                         (f"VoxelNet {n} points", "voxel")]):
        ms = statistics.median(r[index] for r in rounds)
        ours_ms = statistics.median(r[2][key + "_ms"] for r in rounds)
        ratios = [r[2][key + "_ms"] / r[index] for r in rounds]
        spread = f"{min(ratios):.2f}–{max(ratios):.2f}" if len(ratios) > 1 else ""
        burn = first[key + "_burn_ms"]
        burn_cols = (f"{burn:.1f} | {burn / rounds[0][index]:.2f}" if burn is not None else "— | —")
        burn_diff = first[key + "_burn_max_abs_diff"]
        burn_diff = f"{burn_diff:.2e}" if burn_diff is not None else "—"
        diff = max(r[2][key + "_max_abs_diff"] for r in rounds)
        print(f"| {name} | {ms:.1f} | {ours_ms:.1f} | {ours_ms / ms:.2f} ({spread}) "
              f"| {burn_cols} | {diff:.2e} / {burn_diff} | {first[key + '_max_abs_output']:.2f} |")


if __name__ == "__main__":
    main()
