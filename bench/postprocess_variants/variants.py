"""`airint eval fsod` with every run's final novel head also scored under other detection post-processing
(score threshold, detections per image, NMS IoU): the same head each time, so the differences are not
run-to-run noise. The default (the model's: score >= 0.05, 50 detections a photo, NMS 0.5) is `final`;
the others go to `final["variants"]`.

    python bench/postprocess_variants/variants.py eval fsod ...   # eval fsod's own arguments
    python bench/postprocess_variants/variants.py summary A.json [B.json ...]
"""
import collections
import json
import sys

import numpy as np

import eval.fsod as F
from cli import main as cli

VARIANTS = {"d100": (0.05, 100, 0.5), "t001_d100": (0.001, 100, 0.5), "t001_d100_n6": (0.001, 100, 0.6),
            "t001_d50": (0.001, 50, 0.5)}  # name: (score threshold, detections a photo, NMS IoU)
_evaluate = F.evaluate


def evaluate(model, ec, eval_imgs, predictor, classes, thresh=None):
    ap = _evaluate(model, ec, eval_imgs, predictor, classes, thresh)
    if thresh is None:  # a curve point or the base classes after: only the final novel head is varied
        return ap
    rh = model.roi_heads
    keep = rh.score_thresh, rh.detections_per_img, rh.nms_thresh
    try:
        ap["variants"] = {}
        for name, (rh.score_thresh, rh.detections_per_img, rh.nms_thresh) in VARIANTS.items():
            v = _evaluate(model, ec, eval_imgs, predictor, classes)
            ap["variants"][name] = {"AP": v["AP"], "AP50": v["AP50"],
                                    "per_class": {c: v["per_class"][c]["AP50"] for c in classes}}
    finally:
        rh.score_thresh, rh.detections_per_img, rh.nms_thresh = keep
    return ap


def summary(paths):
    table = collections.defaultdict(lambda: collections.defaultdict(list))
    for path in paths:
        for r in json.load(open(path))["runs"]:
            row = table[(r["method"], r["shots"])]
            row["default"].append(r["final"]["AP50"])
            for name, v in r["final"].get("variants", {}).items():
                row[name].append(v["AP50"])
    names = ["default"] + list(VARIANTS)
    print("| method | shots | seeds | " + " | ".join(names) + " |")
    print("|---|---|---|" + "---|" * len(names))
    for (method, shots), row in sorted(table.items()):
        cells = [f"{np.mean(row[n]):.2f}" if row[n] else "–" for n in names]
        print(f"| {method} | {shots} | {len(row['default'])} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    if sys.argv[1:2] == ["summary"]:
        summary(sys.argv[2:])
    else:
        F.evaluate = evaluate
        sys.exit(cli.main(sys.argv[1:]))
