"""``airint eval fsod``: few-shot detection on a base/novel split, TFA vs AirInteraction vs imprint-only.

For each seed and K, K shots (instances) per novel class are drawn from the train split
(TFA's rule, :func:`shared.fewshot.k_shot_images`), plus a K-shot set of the base classes that
every method fine-tunes with (against forgetting). Methods, each given the same wall-clock budget:

* ``tfa``: the whole balanced K-shot set from the start, uniform minibatches, novel weights random.
* ``air-r{r}``: the novel shots arrive online (one every ``--arrival`` s, classes interleaved);
  the first box of a class imprints its weight at once; minibatches mix base and novel images
  with novel images ``r`` times as often (weighted mixture).
* ``imprint``: all shots imprinted, no training.

The clock counts fine-tuning and caching (the frozen part of each shot image runs once), not
evaluation. AP (0.5:0.95) and AP50 through pycocotools on the eval splits, per novel class and
mean; base AP before and after (forgetting); AP at wall-clock checkpoints.
"""
from __future__ import annotations

import argparse
import copy
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np
import torch

from shared.detdata import ProgressBar, build_eval_cache, coco_ap, load_split, predict_from_cache
from shared.detector import last_layer, load_checkpoint, read_bgr
from shared.fewshot import FineTuner, TFASampler, WeightedMixtureSampler, cache_image, imprint, k_shot_images
from services.detector_args import add_fsod_arguments as add_arguments  # noqa: F401 (main, tests)
from shared.paths import aquarium_dir

log = logging.getLogger("airint.eval_fsod")
DEFAULT_CHECKPOINTS = (5, 10, 20, 30, 60, 120, 300)


class Clock:
    """Wall clock that stops while we evaluate."""

    def __init__(self):
        self.t = 0.0
        self._start = None

    def run(self):
        self._start = time.perf_counter()

    def pause(self):
        if self._start is not None:
            self.t += time.perf_counter() - self._start
            self._start = None

    def now(self) -> float:
        return self.t + (time.perf_counter() - self._start if self._start is not None else 0.0)


class ShotCache:
    """Memoised frozen-part caches; the time each took is charged to the run that uses it."""

    def __init__(self, model, images):
        self.model, self.images, self.memo = model, images, {}

    def get(self, i: int, box_idx: list[int], kind: str):
        key = (i, tuple(box_idx))
        if key not in self.memo:
            im = self.images[i]
            t = time.perf_counter()
            c = cache_image(self.model, read_bgr(im.path), im.boxes[box_idx], [im.labels[j] for j in box_idx],
                            key=f"{i}:{','.join(map(str, box_idx))}", kind=kind)
            self.memo[key] = (c, time.perf_counter() - t)
        c, dt = self.memo[key]
        c.kind = kind
        return c, dt


def evaluate(model, ec, eval_imgs, predictor, classes):
    return coco_ap(eval_imgs, predict_from_cache(model, ec, predictor), predictor.slot_names, classes)


def run_method(method, model, ec, eval_imgs, shots_novel, shots_base, cache, novel, checkpoints, args, seed):
    """One run; returns {'curve': [(t, AP, AP50)], 'final': ap dict, 'base_after': ap dict}."""
    pred = copy.deepcopy(last_layer(model))
    clock = Clock()
    curve = []
    ft = FineTuner(pred, lr=args.lr, seed=seed)
    base_items = [(i, b, "base") for i, b in shots_base]
    if method == "imprint":
        feats = {}
        for i, b in shots_novel:
            c, _ = cache.get(i, b, "novel")
            for lab in set(c.gt_labels):
                feats.setdefault(lab, []).append(c.gt_features(lab))
        for lab in novel:
            if lab in feats:
                imprint(pred, lab, torch.cat(feats[lab]))
        ap = evaluate(model, ec, eval_imgs, pred, novel)
        return {"curve": [(t, ap["AP"], ap["AP50"]) for t in checkpoints], "final": ap,
                "base_after": evaluate(model, ec, eval_imgs, pred, args.base_list), "iterations": 0}
    clock.run()
    pending = []  # (arrival time, item)
    if method == "tfa":
        for lab in novel:
            pred.add_class(lab, copy_regression=False)  # random init (TFA)
        for i, b, kind in base_items + [(i, b, "novel") for i, b in shots_novel]:
            c, dt = cache.get(i, b, kind)
            clock.t += dt
            ft.add(c)
        sampler = TFASampler(list(ft.pool), seed=seed)
    else:
        r = float(method.split("-r")[1])
        sampler = WeightedMixtureSampler(ratio=r, seed=seed)
        for i, b, kind in base_items:
            c, dt = cache.get(i, b, kind)
            clock.t += dt
            ft.add(c)
            sampler.add(c.key, "base")
        pending = [(k * args.arrival, item) for k, item in enumerate(shots_novel)]
    ck = list(checkpoints)
    while ck:
        now = clock.now()
        while pending and pending[0][0] <= now:
            _, (i, b) = pending.pop(0)
            c, dt = cache.get(i, b, "novel")
            clock.t += dt
            for lab in sorted(set(c.gt_labels)):
                if pred.slot_of(lab) is None:
                    imprint(pred, lab, c.gt_features(lab))  # instant class
            ft.add(c)
            sampler.add(c.key, "novel")
        if clock.now() >= ck[0]:
            clock.pause()
            t = ck.pop(0)
            final = evaluate(model, ec, eval_imgs, pred, novel)  # the last checkpoint is the budget
            curve.append((t, final["AP"], final["AP50"]))
            clock.run()
            continue
        ft.step(sampler.sample(args.batch))
    clock.pause()
    return {"curve": curve, "final": final, "base_after": evaluate(model, ec, eval_imgs, pred, args.base_list),
            "iterations": ft.iteration, "it_per_s": ft.iteration / max(clock.t, 1e-9)}


def summarise(runs: dict, novel) -> dict:
    """runs[(K, method)] = list over seeds -> mean/std tables."""
    out = {}
    for (k, m), rs in runs.items():
        ap = np.array([r["final"]["AP"] for r in rs])
        ap50 = np.array([r["final"]["AP50"] for r in rs])
        base = np.array([r["base_after"]["AP"] for r in rs])
        curve_t = [t for t, _, _ in rs[0]["curve"]]
        curve50 = np.array([[c[2] for c in r["curve"]] for r in rs])
        per_class = {c: {"AP50": float(np.mean([r["final"]["per_class"][c]["AP50"] for r in rs])),
                         "AP": float(np.mean([r["final"]["per_class"][c]["AP"] for r in rs]))} for c in novel}
        out[f"{k}shot/{m}"] = {"shots": k, "method": m, "seeds": len(rs),
                               "novel_AP": [float(ap.mean()), float(ap.std())],
                               "novel_AP50": [float(ap50.mean()), float(ap50.std())],
                               "base_AP_after": [float(base.mean()), float(base.std())],
                               "per_class": per_class, "curve_t": curve_t,
                               "curve_AP50": [float(x) for x in curve50.mean(0)],
                               "curve_AP50_std": [float(x) for x in curve50.std(0)],
                               "iterations": float(np.mean([r["iterations"] for r in rs])),
                               "it_per_s": float(np.mean([r.get("it_per_s", 0.0) for r in rs]))}
    return out


def format_table(summary: dict, base_before: dict, novel) -> str:
    lines = ["| shots | method | novel AP50 | novel AP | base AP after | " + " | ".join(f"{c} AP50" for c in novel) + " |",
             "|---|---|---|---|---|" + "---|" * len(novel)]
    for s in summary.values():
        pc = " | ".join(f"{s['per_class'][c]['AP50']:.1f}" for c in novel)
        lines.append(f"| {s['shots']} | {s['method']} | {s['novel_AP50'][0]:.1f} ± {s['novel_AP50'][1]:.1f} | "
                     f"{s['novel_AP'][0]:.1f} ± {s['novel_AP'][1]:.1f} | {s['base_AP_after'][0]:.1f} | {pc} |")
    lines.append(f"\nbase AP before fine-tuning: {base_before['AP']:.1f} (AP50 {base_before['AP50']:.1f})")
    t = next(iter(summary.values()))["curve_t"]
    lines.append("\nnovel AP50 at wall-clock seconds (mean over seeds):\n")
    lines.append("| shots | method | " + " | ".join(f"{x:g}s" for x in t) + " |")
    lines.append("|---|---|" + "---|" * len(t))
    for s in summary.values():
        lines.append(f"| {s['shots']} | {s['method']} | " + " | ".join(f"{v:.1f}" for v in s["curve_AP50"]) + " |")
    return "\n".join(lines)


def plot(summary: dict, path: str, shots) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, len(shots), figsize=(5 * len(shots), 4), squeeze=False)
    for ax, k in zip(axes[0], shots):
        for s in summary.values():
            if s["shots"] != k:
                continue
            m, sd = np.array(s["curve_AP50"]), np.array(s["curve_AP50_std"])
            ax.plot(s["curve_t"], m, marker="o", label=s["method"])
            ax.fill_between(s["curve_t"], m - sd, m + sd, alpha=0.15)
        ax.set_xscale("log")
        ax.set_xlabel("wall-clock seconds of fine-tuning")
        ax.set_ylabel("novel AP50")
        ax.set_title(f"{k}-shot")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def run(args) -> dict:
    torch.set_num_threads(max(1, args.threads))
    base = [c.strip() for c in args.base.split(",") if c.strip()]
    novel = [c.strip() for c in args.novel.split(",") if c.strip()]
    args.base_list = base
    dataset = args.dataset or str(aquarium_dir())
    model = load_checkpoint(args.checkpoint)
    missing = [c for c in base if last_layer(model).slot_of(c) is None]
    if missing:
        raise SystemExit(f"base classes {missing} are not in the checkpoint's classes {last_layer(model).class_names}")
    train_imgs, _ = load_split(dataset, args.train_splits.split(","), keep=base + novel)
    eval_imgs, _ = load_split(dataset, args.eval_splits.split(","), keep=base + novel)
    if args.max_eval_images:
        eval_imgs = eval_imgs[: args.max_eval_images]
    ec = build_eval_cache(model, eval_imgs)
    base_before = evaluate(model, ec, eval_imgs, last_layer(model), base)
    checkpoints = sorted(args.checkpoints or [t for t in DEFAULT_CHECKPOINTS if t <= args.budget])
    if not checkpoints or checkpoints[-1] < args.budget:
        checkpoints.append(args.budget)
    chosen = set(args.methods.split(","))
    methods = (["tfa"] if "tfa" in chosen else []) + ([f"air-r{r:g}" for r in args.ratio] if "air" in chosen else []) \
        + (["imprint"] if "imprint" in chosen else [])
    cache = ShotCache(model, train_imgs)
    runs: dict = {}
    n_runs = args.seeds * len(args.shots) * len(methods)
    bar = ProgressBar(n_runs, "eval fsod")
    est = (len(methods) - 1) * args.budget * args.seeds * len(args.shots)
    print(f"eval fsod: {n_runs} runs, >= {est / 60:.0f} min of fine-tuning budget", file=sys.stderr)
    for seed in range(args.seeds):
        for k in args.shots:
            shots_novel = []
            per_class = {c: k_shot_images(train_imgs, c, k, seed) for c in novel}
            for j in range(max((len(v) for v in per_class.values()), default=0)):  # interleave classes
                shots_novel += [v[j] for v in per_class.values() if j < len(v)]
            shots_base = [s for c in base for s in k_shot_images(train_imgs, c, k, seed + 1000)]
            for m in methods:
                r = run_method(m, model, ec, eval_imgs, shots_novel, shots_base, cache, novel, checkpoints, args, seed)
                runs.setdefault((k, m), []).append(r)
                bar.update(postfix=f"seed {seed} {k}-shot {m} AP50 {r['final']['AP50']:.1f}")
                if args.json:  # partial results survive an interrupted run
                    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
                    Path(args.json + ".partial").write_text(json.dumps(
                        {"base_before": base_before, "summary": summarise(runs, novel),
                         "table": format_table(summarise(runs, novel), base_before, novel)}, indent=1))
    bar.close()
    summary = summarise(runs, novel)
    result = {"command": " ".join(sys.argv), "dataset": dataset, "checkpoint": args.checkpoint, "base": base,
              "novel": novel, "budget_s": args.budget, "seeds": args.seeds, "arrival_s": args.arrival,
              "eval_images": len(eval_imgs), "base_before": base_before, "summary": summary,
              "table": format_table(summary, base_before, novel)}
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result, indent=1))
    if args.plot:
        plot(summary, args.plot, args.shots)
    return result


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="airint eval fsod")
    add_arguments(p)
    args = p.parse_args(argv)
    print(run(args)["table"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
