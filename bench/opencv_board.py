#!/usr/bin/env python3
"""OpenCV's calibrateCamera on the corners mocapd detected (issue 3's board benchmark).

Usage: bench/opencv_board.py CORNERS.json [REPEATS]
CORNERS.json comes from `mocap calibrate board ... --corners CORNERS.json` (9x6 board, 25 mm). Prints
OpenCV's RMS and intrinsics on exactly those corners, and the median wall time of calibrateCamera (flags 0,
OpenCV's default criteria) over REPEATS runs, to set beside `cargo bench -p mocapd --bench calibration`
(board_solve_13_left_views).
"""
import json
import statistics
import sys
import time

import cv2
import numpy as np

views = json.load(open(sys.argv[1]))
repeats = int(sys.argv[2]) if len(sys.argv) > 2 else 20
cols, rows, square = 9, 6, 0.025
obj = np.zeros((cols * rows, 3), np.float32)
obj[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * square
objpoints = [obj] * len(views)
imgpoints = [np.array(v["corners"], np.float32).reshape(-1, 1, 2) for v in views]
size = tuple(views[0]["image_size"])
times = []
for _ in range(repeats):
    t0 = time.perf_counter()
    rms, K, dist, _, _ = cv2.calibrateCamera(objpoints, imgpoints, size, None, None)
    times.append(time.perf_counter() - t0)
print(json.dumps({
    "opencv": cv2.__version__,
    "views": len(views),
    "rms_px": rms,
    "fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2],
    "dist": dist.ravel().tolist(),
    "median_s": statistics.median(times),
}, indent=1))
