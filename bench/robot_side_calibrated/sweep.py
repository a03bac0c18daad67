"""Tables of bench/robot_side_calibrated/ from the probe's score files (``--scores``): other moves of the
class hit and false alarms, each head at its threshold calibrated at a rate, against one fixed threshold.

    .venv/bin/python bench/robot_side_calibrated/sweep.py bench/robot_side_calibrated/*_scores.json
"""
import json
import sys

import numpy as np
import torch

from research.probe_same_object import share
from shared.detection.calibrate import threshold_at

RATES = [0.0, 0.025, 0.05, 0.075, 0.1, 0.125, 0.15, 0.2]
FIXED = [0.9, 0.7, 0.6, 0.5, 0.4, 0.3, 0.2]


def row(moves, thresholds):
    pairs = [({k: np.asarray(v) for k, v in m.items() if isinstance(v, list)}, t) for m, t in zip(moves, thresholds)]
    return (np.mean([share(m["later"], t) for m, t in pairs]), np.nanmean([share(m["others"], t) for m, t in pairs]),
            np.mean([share(m["false_alarms"], t) for m, t in pairs]), np.mean(thresholds))


for path in sys.argv[1:]:
    d = json.load(open(path))
    s, moves = d["settings"], d["moves"]
    print(f"\n{path}: {len(moves)} moves, {s['iterations']} iterations, {len(moves[0]['calibration'])} calibration "
          f"photos, {d['false_alarm_frames']} false-alarm frames")
    print("| threshold | mean threshold | later frames hit | other moves of the class hit | false alarms |")
    print("|---|---:|---:|---:|---:|")
    for q in RATES:
        ts = [threshold_at(torch.tensor(m["calibration"]), q, s["floor"]) for m in moves]
        later, others, fa, mt = row(moves, ts)
        print(f"| calibrated at {q:.1%} | {mt:.2f} | {later:.0%} | {others:.1%} | {fa:.1%} |")
    for t in FIXED:
        later, others, fa, _ = row(moves, [t] * len(moves))
        print(f"| {t:g} | {t:.2f} | {later:.0%} | {others:.1%} | {fa:.1%} |")
