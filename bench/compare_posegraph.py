"""Pose-graph optimisation: pvmap against GTSAM's Levenberg-Marquardt on the same g2o files.

With --init: the initialisations compared instead. pvmap from its chordal start
(`pvmap bench posegraph FILE --chordal`) against GTSAM's InitializePose3 + LM, each final
estimate costed in both conventions (pvmap's cost and g2o chi2 of GTSAM's estimate by
`pvmap bench posegraph GTSAM_RESULT --max-iterations 0`; GTSAM's error of pvmap's estimate by
gtsam.readG2o), and pvmap's LM restarted from GTSAM's estimate (same basin when it returns to
pvmap's own optimum). Synthetic graphs with large rotation noise come from
`pvmap bench posegraph --synthetic N --write-synthetic FILE --rotation-noise-rad R`.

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


def pvmap_costs(pvmap, path, *extra):
    out = subprocess.run([pvmap, "bench", "posegraph", path, *extra], check=True, capture_output=True, text=True).stdout
    chi2 = float(re.search(r"g2o_chi2 [0-9.e+-]+ -> ([0-9.e+-]+)", out).group(1))
    cost = float(re.search(r"pvmap_cost [0-9.e+-]+ -> ([0-9.e+-]+)", out).group(1))
    secs = float(re.search(r"solve_s ([0-9.]+)", out).group(1))
    return cost, chi2, secs


def compare_init(pvmap, paths):
    import os
    import tempfile

    tmp = tempfile.mkdtemp(prefix="pvmap_init_")
    print("pvmap: chordal start + LM; GTSAM: InitializePose3 + LM. Costs: pvmap's (1/2 sum r'Wr, r = Log = [rho; omega]),")
    print("g2o chi2, GTSAM's graph.error. 'pvmap LM from GTSAM' restarts pvmap from GTSAM's estimate.")
    print(f"{'graph':<30}{'pvmap cost':>14}{'g2o chi2':>14}{'GTSAM err':>14}  |{'GTSAM: pvmap cost':>18}{'g2o chi2':>14}{'GTSAM err':>14}  |{'pvmap LM from GTSAM':>20}")
    for path in paths:
        name = os.path.basename(path)
        ours = os.path.join(tmp, name + ".pvmap.g2o")
        theirs = os.path.join(tmp, name + ".gtsam.g2o")
        p_cost, p_chi2, _ = pvmap_costs(pvmap, path, "--chordal", "--out", ours)
        graph, initial = gtsam.readG2o(path, True)
        prior = gtsam.noiseModel.Diagonal.Variances(np.full(6, 1e-8))
        first = initial.keys()[0]
        graph.add(gtsam.PriorFactorPose3(first, initial.atPose3(first), prior))
        start = gtsam.InitializePose3.initialize(graph)
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(100)
        params.setRelativeErrorTol(1e-9)
        result = gtsam.LevenbergMarquardtOptimizer(graph, start, params).optimize()
        g_err = graph.error(result)
        gtsam.writeG2o(graph, result, theirs)
        _, ours_est = gtsam.readG2o(ours, True)
        p_gerr = graph.error(ours_est)
        g_cost, g_chi2, _ = pvmap_costs(pvmap, theirs, "--max-iterations", "0")
        back, _, _ = pvmap_costs(pvmap, theirs)
        print(f"{name:<30}{p_cost:>14.4f}{p_chi2:>14.4f}{p_gerr:>14.4f}  |{g_cost:>18.4f}{g_chi2:>14.4f}{g_err:>14.4f}  |{back:>20.4f}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--pvmap", required=True)
    ap.add_argument("--init", action="store_true", help="compare initialisations (see the module doc)")
    ap.add_argument("files", nargs="+")
    args = ap.parse_args()
    print(cpuinfo.describe(), flush=True)
    if args.init:
        compare_init(args.pvmap, args.files)
        return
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
