"""moocore's own results on fixed fronts, as an oracle for the Rust side
(tests/oracle.rs): per-set hypervolume, the attainment surfaces of every
level, and the EAF difference of two groups of fronts evaluated at probe
points (from eafdiff's rectangles).

Usage: moocore_oracle.py JSON, where JSON is {"a": [[[x, y], ...], ...],
"b": [...], "reference": [x, y], "probes": [[x, y], ...]}. Prints one JSON
object: {"hv_a": [...], "hv_b": [...], "surfaces_a": {"k": [[x, y], ...]},
"eafdiff": [value at each probe], "version": moocore's}.
"""

import json
import sys

import moocore
import numpy as np


def stacked(fronts):
    rows = [[x, y, i + 1] for i, f in enumerate(fronts) for x, y in f]
    return np.array(rows, dtype=float)


def main():
    spec = json.loads(sys.argv[1])
    a, b, ref = spec["a"], spec["b"], np.array(spec["reference"], dtype=float)
    report = {"version": moocore.__version__}
    report["hv_a"] = [float(moocore.hypervolume(np.array(f, dtype=float), ref=ref)) for f in a]
    report["hv_b"] = [float(moocore.hypervolume(np.array(f, dtype=float), ref=ref)) for f in b]
    xa = stacked(a)
    levels = moocore.eaf(xa[:, :-1], xa[:, -1])
    surfaces = {}
    for x, y, pct in levels:
        k = int(round(pct * len(a) / 100.0))
        surfaces.setdefault(str(k), []).append([float(x), float(y)])
    report["surfaces_a"] = surfaces
    rects = moocore.eafdiff(xa, stacked(b), rectangles=True)
    values = []
    for px, py in spec["probes"]:
        v = 0.0
        for x1, y1, x2, y2, d in rects:
            if x1 <= px < x2 and y1 <= py < y2:
                v = float(d)
                break
        values.append(v)
    report["eafdiff"] = values
    print(json.dumps(report))


if __name__ == "__main__":
    main()
