"""Pose-graph optimisation: pvmap against GTSAM's Levenberg-Marquardt on the same g2o files.

Both start from the file's initial values; GTSAM gets a tight prior on the first pose (pvmap
holds it fixed). Times are wall seconds of the optimisation alone; GTSAM's error is its own
convention (½ Σ rᵀΩr, r = [Log ΔR; Δt]) and pvmap prints g2o's χ², so compare each with its
published optimum rather than with each other.
"""
import argparse
import re
import subprocess
import time

import gtsam
import numpy as np
import cpuinfo  # noqa: E402  (bench/cpuinfo.py)


def gtsam_solve(path):
    graph, initial = gtsam.readG2o(path, True)
    prior = gtsam.noiseModel.Diagonal.Variances(np.full(6, 1e-8))
    first = initial.keys()[0]
    graph.add(gtsam.PriorFactorPose3(first, initial.atPose3(first), prior))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(100)
    params.setRelativeErrorTol(1e-9)
    start = time.perf_counter()
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, initial, params)
    result = optimizer.optimize()
    seconds = time.perf_counter() - start
    return seconds, optimizer.iterations(), graph.error(result)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--pvmap", required=True)
    ap.add_argument("files", nargs="+")
    args = ap.parse_args()
    print(cpuinfo.describe(), flush=True)
    print(f"{'graph':<28}{'pvmap s':>9}{'it':>4}{'g2o chi2':>14}{'gtsam s':>9}{'it':>4}{'gtsam err':>12}{'pvmap/gtsam':>13}")
    for path in args.files:
        out = subprocess.run([args.pvmap, "bench", "posegraph", path], check=True, capture_output=True, text=True).stdout
        secs = float(re.search(r"solve_s ([0-9.]+)", out).group(1))
        its = int(re.search(r"iterations (\d+)", out).group(1))
        chi2 = float(re.search(r"g2o_chi2 [0-9.e+-]+ -> ([0-9.e+-]+)", out).group(1))
        g_secs, g_its, g_err = gtsam_solve(path)
        name = path.split("/")[-1]
        print(f"{name:<28}{secs:>9.3f}{its:>4}{chi2:>14.4f}{g_secs:>9.3f}{g_its:>4}{g_err:>12.4f}{secs / g_secs:>13.2f}")


if __name__ == "__main__":
    main()
