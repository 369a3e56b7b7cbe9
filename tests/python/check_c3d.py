#!/usr/bin/env python3
"""Print what ezc3d reads from a C3D file, as one JSON object on stdout.

Usage: check_c3d.py PATH [--all-frames]

Used by tests/tests/c3d_ezc3d.rs to cross-check mocapd's C3D writer and reader against ezc3d
(pip install ezc3d numpy). Keys:

  points, frames, rate_hz, labels, first_frame (0-based, as ezc3d reports it), point_scale,
  first_frame_xyz   [[x, y, z] or null (invalid) per point] for the first frame,
  residuals         first frame, per point (ezc3d gives -1 for an invalid point),
  camera_masks      first frame, per point, as an integer (bit i = camera i+1),
  analog_channels, analog_rate_hz, analog_labels,
  analog_first_frame  the first frame's analog samples, sample-major (all channels of sample 1, ...),
  header_events     {"times": [...], "labels": [...]}: the header's event slots (ezc3d reports all 18),
  event_labels, event_contexts, event_times: the EVENT group's LABELS, CONTEXTS and TIMES (flat: minutes,
                    seconds, ...), empty when absent,
  with --all-frames also xyz, all_residuals, all_camera_masks: [frame][point], and all_analog: [frame]
  [sample-major values].

Exit status: 0 ok, 2 usage, 3 ezc3d or numpy cannot be imported, 4 ezc3d cannot read the file.
NaN is not JSON: invalid coordinates are written as null.
"""

import json
import math
import sys


def main(argv):
    all_frames = "--all-frames" in argv
    paths = [a for a in argv if not a.startswith("--")]
    if len(paths) != 1:
        print(__doc__, file=sys.stderr)
        return 2
    try:
        import ezc3d
        import numpy as np
    except ImportError as e:
        print(f"cannot import ezc3d/numpy: {e}", file=sys.stderr)
        return 3
    try:
        c = ezc3d.c3d(paths[0], extract_forceplat_data=False)
    except Exception as e:  # ezc3d raises RuntimeError, ValueError, IndexError...
        print(f"ezc3d cannot read {paths[0]}: {type(e).__name__}: {e}", file=sys.stderr)
        return 4

    header = c["header"]
    params = c["parameters"]

    def series(group, name):
        """NAME, NAME2, NAME3, ... concatenated, as ezc3d's pointNames() does."""
        out = []
        if group not in params:
            return out
        i = 1
        while True:
            key = name if i == 1 else f"{name}{i}"
            if key not in params[group]:
                return out
            out.extend(str(v) for v in params[group][key]["value"])
            i += 1

    points = c["data"]["points"]  # (4, n_points, n_frames)
    meta = c["data"]["meta_points"]
    residuals = meta["residuals"]  # (1, n_points, n_frames)
    masks = meta["camera_masks"]  # (7, n_points, n_frames) bool
    n_points, n_frames = points.shape[1], points.shape[2]

    def xyz(f, p):
        v = [float(points[k, p, f]) for k in range(3)]
        return None if any(math.isnan(x) for x in v) else v

    def mask(f, p):
        return int(sum(1 << i for i in range(masks.shape[0]) if masks[i, p, f]))

    scale = params.get("POINT", {}).get("SCALE", {}).get("value", [])
    analogs = c["data"]["analogs"]  # (1, channels, n_frames * samples_per_frame)
    n_channels = analogs.shape[1] if analogs.ndim == 3 else 0
    spf = analogs.shape[2] // n_frames if n_frames and n_channels else 0
    out = {
        "points": int(header["points"]["size"]),
        "frames": int(n_frames),
        "first_frame": int(header["points"]["first_frame"]),
        "rate_hz": float(header["points"]["frame_rate"]),
        "point_scale": float(scale[0]) if len(scale) else None,
        "labels": series("POINT", "LABELS"),
        "first_frame_xyz": [xyz(0, p) for p in range(n_points)] if n_frames else [],
        "residuals": [float(residuals[0, p, 0]) for p in range(n_points)] if n_frames else [],
        "camera_masks": [mask(0, p) for p in range(n_points)] if n_frames else [],
        "analog_channels": int(header["analogs"]["size"]),
        "analog_rate_hz": float(header["analogs"]["frame_rate"]),
        "analog_labels": series("ANALOG", "LABELS"),
        "analog_first_frame": [float(analogs[0, ch, s]) for s in range(spf) for ch in range(n_channels)],
    }
    events = header.get("events", {})
    out["header_events"] = {
        "times": [float(t) for t in events.get("events_time", [])],
        "labels": [str(l) for l in events.get("events_label", [])],
    }
    out["event_labels"] = series("EVENT", "LABELS")
    out["event_contexts"] = series("EVENT", "CONTEXTS")
    times = params.get("EVENT", {}).get("TIMES", {}).get("value", [])
    out["event_times"] = [float(t) for t in np.asarray(times, dtype=float).flatten(order="F")] if len(times) else []
    if all_frames:
        out["all_analog"] = [
            [float(analogs[0, ch, f * spf + s]) for s in range(spf) for ch in range(n_channels)] for f in range(n_frames)
        ] if spf else []
        out["xyz"] = [[xyz(f, p) for p in range(n_points)] for f in range(n_frames)]
        out["all_residuals"] = np.asarray(residuals[0].T, dtype=float).tolist()
        out["all_camera_masks"] = [[mask(f, p) for p in range(n_points)] for f in range(n_frames)]
    json.dump(out, sys.stdout)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
