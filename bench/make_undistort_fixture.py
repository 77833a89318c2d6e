"""Writes tests/data/opencv_undistort_fr1.txt: OpenCV's undistortPoints on a pixel grid of the TUM
freiburg1 colour camera (its published Brown-Conrady coefficients), the reference pvmap's own
undistortion is tested against (tests/layouts_real.rs). Run from the repository root with the bench
venv: bench/.venv/bin/python bench/make_undistort_fixture.py
"""
import cv2
import numpy as np

K = np.array([[517.3, 0.0, 318.6], [0.0, 516.5, 255.3], [0.0, 0.0, 1.0]])
D = np.array([0.2624, -0.9531, -0.0054, 0.0026, 1.1633])
us, vs = np.meshgrid(np.arange(0, 640, 40, dtype=np.float64), np.arange(0, 480, 40, dtype=np.float64))
pts = np.stack([us.ravel(), vs.ravel()], axis=1).reshape(-1, 1, 2)
# Iterate to convergence: OpenCV's default of 5 fixed-point iterations stops short at the corners.
criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
out = cv2.undistortPoints(pts, K, D, None, None, K, criteria).reshape(-1, 2)
with open("tests/data/opencv_undistort_fr1.txt", "w") as f:
    f.write(f"# OpenCV {cv2.__version__} undistortPoints (100 iterations, eps 1e-12), TUM freiburg1: K fx fy cx cy = 517.3 516.5 318.6 255.3, "
            "D = 0.2624 -0.9531 -0.0054 0.0026 1.1633\n# u_distorted v_distorted u_undistorted v_undistorted (pixels)\n")
    for (u, v), (x, y) in zip(pts.reshape(-1, 2), out):
        f.write(f"{u:.1f} {v:.1f} {x:.9f} {y:.9f}\n")
print(f"wrote {len(out)} points")
