#!/usr/bin/env python3
"""Print what OpenCV's own cv2.FileStorage reads from FileStorage files, as one JSON object on stdout.

Usage: check_opencv_storage.py PATH...

Used by tests/tests/opencv_storage.rs to check that the YAML and XML camera files mocapd writes open in
OpenCV with the same numbers (pip install opencv-python-headless). Output:

  {"PATH": {"KEY": VALUE, ...}, ...}

for every top-level key of each file, where VALUE is
  {"type": "int", "value": "640"}                       integers,
  {"type": "real", "value": "535.91573396163199"}       reals,
  {"type": "string", "value": "cam0"}                   strings,
  {"type": "matrix", "rows": 3, "cols": 3, "data": ["535.9...", ...]}   opencv-matrix nodes, row-major,
  {"type": "seq", "items": [VALUE, ...]}                sequences,
  {"type": "map"}                                       other maps (not expanded).
Numbers are given as Python repr strings (shortest round-trip form), so the reader on the other side
can parse them exactly (JSON readers need not round floats correctly).

Exit status: 0 ok, 2 usage, 3 cv2 cannot be imported, 4 OpenCV cannot open a file.
"""

import json
import sys


def node_value(node):
    if node.isInt():
        return {"type": "int", "value": repr(int(node.real()))}
    if node.isReal():
        return {"type": "real", "value": repr(float(node.real()))}
    if node.isString():
        return {"type": "string", "value": node.string()}
    if node.isSeq():
        return {"type": "seq", "items": [node_value(node.at(i)) for i in range(node.size())]}
    if node.isMap():
        mat = node.mat()
        if mat is not None:
            rows, cols = mat.shape[0], (mat.shape[1] if mat.ndim > 1 else 1)
            return {
                "type": "matrix",
                "rows": int(rows),
                "cols": int(cols),
                "data": [repr(float(v)) for v in mat.reshape(-1)],
            }
        return {"type": "map"}
    return {"type": "none"}


def main(argv):
    if not argv:
        print(__doc__, file=sys.stderr)
        return 2
    try:
        import cv2
    except ImportError as e:
        print(f"cannot import cv2: {e}", file=sys.stderr)
        return 3
    out = {}
    for path in argv:
        fs = cv2.FileStorage(path, cv2.FILE_STORAGE_READ)
        if not fs.isOpened():
            print(f"OpenCV cannot open {path}", file=sys.stderr)
            return 4
        root = fs.root()
        out[path] = {key: node_value(fs.getNode(key)) for key in root.keys()}
        fs.release()
    out["_opencv_version"] = cv2.__version__
    json.dump(out, sys.stdout)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
