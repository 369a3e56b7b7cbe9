#!/usr/bin/env python3
"""Project 3D points into every camera of an aniposelib calibration with OpenCV's projectPoints.

Usage: project_points.py CALIBRATION.toml POINTS3D.csv OUT2D.csv SEED NOISE_PX

POINTS3D.csv has the header frame,point,x,y,z (world units of the calibration). For each camera
(aniposelib's conventions: `rotation` a Rodrigues vector and `translation` the tvec of
p_camera = R p_world + t; `matrix` K; `distortions` k1 k2 p1 p2 k3) a point is written when it is
in front of the camera (z > 0), inside the field of view (its normalised radius no more than that of
the image corners undistorted with cv2.undistortPoints: beyond it the distortion polynomial folds
far-off points back onto the sensor) and its pixel falls inside the image. Gaussian noise of
NOISE_PX pixels (numpy default_rng(SEED)) is added to each coordinate. OUT2D.csv gets the header
frame,camera,u,v (camera = the calibration's `name`), the rows of each frame shuffled (same RNG).

Prints one JSON object: {"seen": {"FRAME:POINT": number of cameras that saw it}}.
Exit status: 0 ok, 2 usage, 3 cv2/numpy missing.
"""

import csv
import json
import sys
import tomllib


def main(argv):
    if len(argv) != 5:
        print(__doc__, file=sys.stderr)
        return 2
    cal_path, pts_path, out_path, seed, noise = argv[0], argv[1], argv[2], int(argv[3]), float(argv[4])
    try:
        import cv2
        import numpy as np
    except ImportError as e:
        print(f"cannot import cv2/numpy: {e}", file=sys.stderr)
        return 3
    with open(cal_path, "rb") as f:
        cal = tomllib.load(f)
    cams = [v for k, v in sorted(cal.items()) if k.startswith("cam_")]
    rows = []
    with open(pts_path, newline="") as f:
        for r in csv.DictReader(f):
            rows.append((int(r["frame"]), int(r["point"]), float(r["x"]), float(r["y"]), float(r["z"])))
    pts = np.array([[r[2], r[3], r[4]] for r in rows], dtype=np.float64)
    rng = np.random.default_rng(seed)
    seen = {}
    per_frame = {}
    for cam in cams:
        k = np.array(cam["matrix"], dtype=np.float64)
        dist = np.array(cam["distortions"], dtype=np.float64)
        rvec = np.array(cam["rotation"], dtype=np.float64)
        tvec = np.array(cam["translation"], dtype=np.float64)
        w, h = cam["size"]
        r, _ = cv2.Rodrigues(rvec)
        pc = pts @ r.T + tvec
        corners = np.array([[[0.0, 0.0]], [[w - 1.0, 0.0]], [[0.0, h - 1.0]], [[w - 1.0, h - 1.0]]])
        undist = cv2.undistortPoints(corners, k, dist).reshape(-1, 2)
        max_r = float(np.max(np.hypot(undist[:, 0], undist[:, 1])))
        px, _ = cv2.projectPoints(pts.reshape(-1, 1, 3), rvec, tvec, k, dist)
        px = px.reshape(-1, 2)
        for i, (frame, point, *_xyz) in enumerate(rows):
            z = pc[i, 2]
            if z <= 0:
                continue
            if np.hypot(pc[i, 0] / z, pc[i, 1] / z) > max_r:
                continue
            u, v = px[i] + rng.normal(0.0, noise, 2) if noise > 0 else px[i]
            if not (0.0 <= u <= w - 1.0 and 0.0 <= v <= h - 1.0):
                continue
            per_frame.setdefault(frame, []).append((frame, cam["name"], float(u), float(v)))
            key = f"{frame}:{point}"
            seen[key] = seen.get(key, 0) + 1
    with open(out_path, "w", newline="") as f:
        out = csv.writer(f)
        out.writerow(["frame", "camera", "u", "v"])
        for frame in sorted(per_frame):
            items = per_frame[frame]
            for j in rng.permutation(len(items)):
                fr, name, u, v = items[j]
                out.writerow([fr, name, repr(u), repr(v)])
    json.dump({"seen": seen}, sys.stdout)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
