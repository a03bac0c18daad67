"""``airint eval interest``: run the interestingness filter offline over a stream.

Same scorer and selection as the robot's filter service, no Zenoh. Writes ``frame_index score``
lines (the SubT format); with ground truth (the replay's own, or ``--ground-truth``) it prints
AUC-OP at delta 1, 2, 4 and the fraction of frames the filter would have sent.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from eval.aucop import evaluate_dataset


def run(args: argparse.Namespace, cfg) -> int:
    from shared.data.replay import replay_from_config
    from services.robot.sources import SourceError, open_source
    from services.runtime import limit_threads
    from shared.vision.interest import InterestScorer
    from shared.vision.selection import make_selector

    limit_threads(cfg.runtime.torch_threads)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    gt_path = Path(args.ground_truth) if args.ground_truth else None
    replay = None
    if args.stream == "replay":
        replay = replay_from_config(cfg)
        gt_path = gt_path or out.with_name(out.stem + ".interesting.txt")
        if not args.ground_truth:
            replay.write_ground_truth(gt_path)
        images = (fr.image for fr in replay)
    else:
        try:
            images = open_source(args.stream)
        except SourceError as e:
            print(f"airint eval interest: error: {e}", file=sys.stderr)
            return 2
    if gt_path and not gt_path.exists():
        print(f"airint eval interest: error: ground truth not found: {gt_path}", file=sys.stderr)
        return 2
    f = cfg.filter
    scorer = InterestScorer.from_config(cfg)
    select = make_selector(f.threshold_mode, f.threshold, f.target_ratio, f.ratio_window, f.warmup_frames)
    n = sent = 0
    t0 = time.perf_counter()
    with open(out, "w") as fh:
        for i, img in enumerate(images):
            if args.max_frames and i >= args.max_frames:
                break
            s = scorer.score(img).score
            sent += select(s)
            fh.write(f"{i} {s:.6f}\n")
            n += 1
    elapsed = time.perf_counter() - t0
    summary = {"frames": n, "sent": sent, "send_ratio": sent / max(n, 1), "fps": n / max(elapsed, 1e-9),
               "scores": str(out), "stream": replay.description if replay else args.stream}
    if gt_path:
        if args.max_frames and replay is not None:  # keep ground truth inside the scored frames
            kept = [g for g in replay.interesting_frames() if g < n]
            gt_path.write_text("".join(f"{g}\n" for g in kept))
        summary["ground_truth"] = str(gt_path)
        summary["aucop"] = evaluate_dataset([(str(gt_path), str(out))])["aucop"]
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(f"{n} frames scored at {summary['fps']:.1f} frames/s -> {out}")
        print(f"send ratio {summary['send_ratio']:.3f} ({sent} of {n} frames)")
        if "aucop" in summary:
            print("AUC-OP " + "  ".join(f"delta={k}: {v:.3f}" for k, v in summary["aucop"].items()))
    return 0
