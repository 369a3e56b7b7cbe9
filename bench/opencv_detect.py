#!/usr/bin/env python3
"""OpenCV's threshold + connectedComponentsWithStats on the frame `cargo bench -p mocapd --bench detect`
leaves in target/bench-detect-frame.pgm (1280x1024, 8-bit, 60 markers), one thread, for issue 4's
speed ratio. Usage: bench/opencv_detect.py [FRAME.pgm] [REPEATS]."""
import json
import statistics
import sys
import time

import cv2

path = sys.argv[1] if len(sys.argv) > 1 else "target/bench-detect-frame.pgm"
repeats = int(sys.argv[2]) if len(sys.argv) > 2 else 200
cv2.setNumThreads(1)
img = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
times = []
for _ in range(repeats):
    t0 = time.perf_counter()
    _, binary = cv2.threshold(img, 64, 255, cv2.THRESH_BINARY)
    n, labels, stats, centroids = cv2.connectedComponentsWithStats(binary, connectivity=8)
    times.append(time.perf_counter() - t0)
print(json.dumps({"opencv": cv2.__version__, "components": int(n - 1), "median_ms": 1e3 * statistics.median(times),
                  "min_ms": 1e3 * min(times), "pixels": int(img.size)}))
