"""``airint eval fsod``: few-shot detection on a base/novel split, TFA vs AirInteraction vs imprint-only.

For each seed and K, K shots (instances) per novel class are drawn from the train split
(TFA's rule, :func:`shared.detection.fewshot.k_shot_images`), plus a K-shot set of the base classes that
every method fine-tunes with (against forgetting). Methods, each given the same time budget:

* ``tfa``: the whole balanced K-shot set from the start, uniform minibatches, novel weights random.
* ``air-r{r}``: the novel shots arrive online (one every ``--arrival`` s, classes interleaved);
  the first box of a class imprints its weight at once; minibatches mix base and novel images
  with novel images ``r`` times as often (weighted mixture). Scored as the trainer publishes it: each
  taught row with ``--imprint-blend`` of its ImageNet part from the imprint of its shots so far.
* ``air-r{r}-pool{N}`` (``--base-pool N``): the same, its base images the trainer's standing pool
  (an N-shot set of each base class, ``trainer.base_shots``), cached before the clock starts as the
  trainer caches it before any annotation. More base images put more of the robot's background
  against a new class (docs/detector.md, "A standing base pool").
* ``imprint``: all shots imprinted, no training.

The clock (``--clock``: this thread's CPU time by default, or wall time) counts fine-tuning and
caching (the frozen part of each shot image runs once), not evaluation. AP (0.5:0.95) and AP50
through pycocotools on the eval splits, per novel class and mean; base AP before and after
(forgetting); AP at clock checkpoints; images hit and false alarms at the robot's threshold.
"""
from __future__ import annotations

import copy
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np
import torch

from shared.detection.boxes import on_instance, truth_of
from shared.detection.data import ProgressBar, build_eval_cache, coco_ap, load_split, predict_from_cache
from shared.detection.model import last_layer, load_checkpoint, model_id, read_bgr
from shared.detection.fewshot import (FineTuner, TFASampler, WeightedMixtureSampler, blend_imprint, cache_image,
                                     class_imprints, imprint, k_shot_images)
from shared.paths import aquarium_dir

log = logging.getLogger("airint.eval_fsod")
DEFAULT_CHECKPOINTS = (5, 10, 20, 30, 60, 120, 300)


class Clock:
    """A stopwatch that stops while we evaluate.

    ``cpu``: this thread's CPU time. With one torch thread every operation runs in the calling
    thread, so on an idle core it reads the same as a wall clock; on a shared machine (two seeds
    in parallel, CI beside it) it still charges a run only for its own work.
    """

    def __init__(self, kind: str = "wall"):
        self._read = time.thread_time if kind == "cpu" else time.perf_counter
        self.t = 0.0
        self._start = None

    def run(self):
        self._start = self._read()

    def pause(self):
        if self._start is not None:
            self.t += self._read() - self._start
            self._start = None

    def now(self) -> float:
        return self.t + (self._read() - self._start if self._start is not None else 0.0)


class ShotCache:
    """Memoised frozen-part caches; the time each took is charged to the run that uses it."""

    def __init__(self, model, images, clock: str = "wall", mirror_novel: bool = False):
        self.model, self.images, self.memo = model, images, {}
        self._read = time.thread_time if clock == "cpu" else time.perf_counter
        self.mirror_novel = mirror_novel  # --mirror-shots: the novel shots' boxes averaged with their mirror's

    def get(self, i: int, box_idx: list[int], kind: str):
        key = (i, tuple(box_idx))
        if key not in self.memo:
            im = self.images[i]
            t = self._read()
            c = cache_image(self.model, read_bgr(im.path), im.boxes[box_idx], [im.labels[j] for j in box_idx],
                            key=f"{i}:{','.join(map(str, box_idx))}", kind=kind,
                            mirror=self.mirror_novel and kind == "novel")
            self.memo[key] = (c, self._read() - t)
        c, dt = self.memo[key]
        c.kind = kind
        return c, dt


def evaluate(model, ec, eval_imgs, predictor, classes, thresh: float | None = None):
    """COCO AP of ``classes``; with ``thresh`` also what the robot would do at that score (see below)."""
    dets = predict_from_cache(model, ec, predictor)
    ap = coco_ap(eval_imgs, dets, predictor.slot_names, classes)
    if thresh is not None:
        ap["operating"] = operating_point(eval_imgs, dets, predictor.slot_names, classes, thresh)
    return ap


def operating_point(images, dets, slot_names, classes, thresh: float) -> dict:
    """Per class, at the robot's score threshold: of the images showing it, how many get a box of
    it at IoU >= 0.5 with one of its boxes (``hit``); of the images without it, how many get a box
    of it anyway (``false_alarm``). This is what the operator sees and what the filter fuses."""
    out = {}
    for c in classes:
        hit = n_pos = false_alarm = n_neg = 0
        for im, d in zip(images, dets):
            named = torch.tensor([slot_names[int(l)] == c for l in d["labels"]], dtype=torch.bool).reshape(-1)
            mine = named & (d["scores"] >= thresh)
            gt = truth_of(im.boxes.tolist(), im.labels, c)
            if gt:
                n_pos += 1
                hit += any(on_instance(b, gt) for b in d["boxes"][mine].tolist())
            else:
                n_neg += 1
                false_alarm += bool(mine.any())
        out[c] = {"hit": hit, "images": n_pos, "false_alarm": false_alarm, "others": n_neg}
    rates = [(v["hit"] / v["images"], v["false_alarm"] / max(v["others"], 1)) for v in out.values() if v["images"]]
    return {"thresh": thresh, "per_class": out,
            "hit_rate": float(np.mean([h for h, _ in rates])) if rates else float("nan"),
            "false_alarm_rate": float(np.mean([f for _, f in rates])) if rates else float("nan")}


def run_method(method, model, ec, eval_imgs, shots_novel, shots_base, cache, novel, checkpoints, args, seed,
               shots_pool=None):
    """One run; returns {'curve': [(t, AP, AP50)], 'final': ap dict, 'base_after': ap dict}.

    ``shots_pool`` (AirInteraction with ``--base-pool N``): the base images its mixture draws from
    instead of ``shots_base``, their caching not charged (the trainer caches its pool at start)."""
    pred = copy.deepcopy(last_layer(model))
    clock = Clock(args.clock)
    curve = []
    fixed = [0] + [pred.slot_of(c) for c in args.base_list] if args.fixed == "base" else []
    # the TFA baseline trains its (randomly initialised) regression, as the paper does
    ft = FineTuner(pred, lr=args.lr, seed=seed, fixed_slots=fixed,
                   train_regression=method == "tfa" or args.regression == "train")
    centred = args.imprint == "centred"
    base_items = [(i, b, "base") for i, b in shots_base]
    if method == "imprint":
        shot_caches = [cache.get(i, b, "novel")[0] for i, b in shots_novel]
        for lab, w in class_imprints(shot_caches, novel, pred, centred).items():
            pred.add_class(lab, w)
        ap = evaluate(model, ec, eval_imgs, pred, novel, args.score_thresh)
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
        r = float(method.split("-r")[1].split("-pool")[0])
        sampler = WeightedMixtureSampler(ratio=r, seed=seed)
        # the trainer's standing base pool (trainer.base_shots) is cached at its start, before any
        # annotation arrives: not charged to the run's clock
        charged = shots_pool is None
        for i, b, kind in base_items if charged else [(i, b, "base") for i, b in shots_pool]:
            c, dt = cache.get(i, b, kind)
            clock.t += dt if charged else 0.0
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
                    imprint(pred, lab, c.gt_features(lab), c.background_features() if centred else None)
            ft.add(c)
            sampler.add(c.key, "novel")
        if clock.now() >= ck[0]:
            clock.pause()
            t = ck.pop(0)
            # the last checkpoint is the budget; AirInteraction's rows as the trainer publishes them
            # (blending is not charged: the trainer blends a head's few rows as it encodes it)
            scored = pred
            if method != "tfa" and args.imprint_blend:
                novel_caches = [c for c in ft.pool.values() if c.kind == "novel"]
                scored = blend_imprint(pred, class_imprints(novel_caches, novel, pred, centred), args.imprint_blend)
            final = evaluate(model, ec, eval_imgs, scored, novel, args.score_thresh if not ck else None)
            curve.append((t, final["AP"], final["AP50"]))
            clock.run()
            continue
        ft.step(sampler.sample(args.batch))
    clock.pause()
    return {"curve": curve, "final": final, "base_after": evaluate(model, ec, eval_imgs, scored, args.base_list),
            "iterations": ft.iteration, "it_per_s": ft.iteration / max(clock.t, 1e-9),
            "base_images": sum(c.kind == "base" for c in ft.pool.values())}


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
        op = [r["final"]["operating"] for r in rs if "operating" in r["final"]]  # absent in older files
        hit = np.array([o["hit_rate"] for o in op]) if op else np.array([np.nan])
        fa = np.array([o["false_alarm_rate"] for o in op]) if op else np.array([np.nan])
        out[f"{k}shot/{m}"] = {"shots": k, "method": m, "seeds": len(rs),
                               "hit_rate": [float(hit.mean()), float(hit.std())],
                               "false_alarm_rate": [float(fa.mean()), float(fa.std())],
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
    def pct(v):
        return "–" if np.isnan(v[0]) else f"{100 * v[0]:.0f} %"

    lines = ["| shots | method | seeds | novel AP50 | novel AP | base AP after | " + " | ".join(f"{c} AP50" for c in novel)
             + " | images hit | false alarms |",
             "|---|---|---:|---|---|---|" + "---|" * len(novel) + "---|---|"]
    for s in summary.values():
        pc = " | ".join(f"{s['per_class'][c]['AP50']:.1f}" for c in novel)
        lines.append(f"| {s['shots']} | {s['method']} | {s['seeds']} | {s['novel_AP50'][0]:.1f} ± {s['novel_AP50'][1]:.1f} | "
                     f"{s['novel_AP'][0]:.1f} ± {s['novel_AP'][1]:.1f} | {s['base_AP_after'][0]:.1f} | {pc} | "
                     f"{pct(s.get('hit_rate', [np.nan]))} | {pct(s.get('false_alarm_rate', [np.nan]))} |")
    lines.append(f"\nbase AP before fine-tuning: {base_before['AP']:.1f} (AP50 {base_before['AP50']:.1f}). "
                 "Images hit: of the eval images showing a novel class, the share with a box of it at IoU >= 0.5 "
                 "scored at or above the robot's threshold; false alarms: of the images without it, the share "
                 "with such a box anyway (mean over the novel classes and seeds; – = not measured).")
    t = next(iter(summary.values()))["curve_t"]
    lines.append("\nnovel AP50 after so many seconds of fine-tuning on the budget clock (mean over seeds):\n")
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
        ax.set_xlabel("seconds of fine-tuning (budget clock)")
        ax.set_ylabel("novel AP50")
        ax.set_title(f"{k}-shot")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


SETTINGS = ("model_id", "base", "novel", "budget_s", "checkpoints_s", "arrival_s", "lr", "batch", "imprint", "fixed",
            "clock", "train_splits", "eval_splits", "eval_images", "score_thresh", "regression", "mirror_shots",
            "imprint_blend")
SETTING_DEFAULTS = {"score_thresh": 0.5, "regression": "train",  # settings older result files lack (and had)
                    "mirror_shots": False, "imprint_blend": 0.0}


def group_runs(records: list[dict]) -> dict:
    """[{seed, shots, method, ...}] -> {(K, method): [runs in seed order]} in table order."""
    order = {"tfa": 0, "imprint": 2}
    out: dict = {}
    for r in sorted(records, key=lambda r: (r["shots"], order.get(r["method"], 1), r["method"], r["seed"])):
        out.setdefault((r["shots"], r["method"]), []).append(r)
    return out


def assemble(settings: dict, records: list[dict], base_before: dict, command: str, dataset: str) -> dict:
    runs = group_runs(records)
    summary = summarise(runs, settings["novel"])
    return {"command": command, "dataset": dataset, **settings, "seeds": sorted({r["seed"] for r in records}),
            "base_before": base_before, "summary": summary, "runs": records,
            "table": format_table(summary, base_before, settings["novel"]) if summary else ""}


def load_results(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as e:
        raise SystemExit(f"{path}: not a results file of airint eval fsod ({e})")


def check_same(settings: dict, other: dict, where: str) -> None:
    diff = [k for k in SETTINGS if other.get(k, SETTING_DEFAULTS.get(k)) != settings.get(k, SETTING_DEFAULTS.get(k))]
    if diff:
        raise SystemExit(f"{where} was made with other settings ({', '.join(f'{k}: {other.get(k)!r} vs {settings.get(k)!r}' for k in diff)})")


def merge(args) -> dict:
    """Combine the runs of several result files (made with the same settings) into one table."""
    files = [(f, load_results(Path(f))) for f in args.merge]
    missing = [f for f, r in files if r is None]
    if missing:
        raise SystemExit(f"no such results file: {', '.join(missing)}")
    settings = {k: files[0][1].get(k, SETTING_DEFAULTS.get(k)) for k in SETTINGS}
    seen: dict = {}
    for f, r in files:
        check_same(settings, r, f)
        for run_ in r.get("runs", []):
            seen.setdefault((run_["seed"], run_["shots"], run_["method"]), run_)  # first file wins a duplicate
    result = assemble(settings, list(seen.values()), files[0][1]["base_before"], " ".join(sys.argv),
                      files[0][1].get("dataset", ""))
    result["merged_from"] = [f for f, _ in files]
    write_outputs(args, result)
    return result


def write_outputs(args, result: dict, partial: bool = False) -> None:
    if args.json:
        path = Path(args.json + ".partial" if partial else args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(result, indent=1))
        tmp.replace(path)
    if args.plot and not partial and result["summary"]:
        plot(result["summary"], args.plot, sorted({s["shots"] for s in result["summary"].values()}))


def run(args) -> dict:
    if getattr(args, "merge", None):
        return merge(args)
    if args.clock == "cpu" and args.threads != 1:
        raise SystemExit("--clock cpu measures this thread only: use --threads 1 (or --clock wall)")
    if not 0.0 <= args.imprint_blend <= 1.0:
        raise SystemExit(f"--imprint-blend must be in [0, 1], got {args.imprint_blend}")
    if args.base_pool < 0:
        raise SystemExit(f"--base-pool must be >= 0 (0 = each run's own K-shot base set), got {args.base_pool}")
    torch.set_num_threads(max(1, args.threads))
    base = [c.strip() for c in args.base.split(",") if c.strip()]
    novel = [c.strip() for c in args.novel.split(",") if c.strip()]
    args.base_list = base
    dataset = args.dataset or str(aquarium_dir())
    model = load_checkpoint(args.checkpoint)
    missing = [c for c in base if last_layer(model).slot_of(c) is None]
    if missing:
        raise SystemExit(f"base classes {missing} are not in the checkpoint's classes {last_layer(model).class_names}")
    if set(base) & set(novel):
        raise SystemExit(f"classes both base and novel: {sorted(set(base) & set(novel))}")
    for c in novel:
        if last_layer(model).slot_of(c) is not None:
            # Otherwise its trained row would be reused and the run would measure nothing. The box
            # head and RPN were still trained on it: this measures the fine-tuning, not novelty.
            last_layer(model).remove_class(c)
            print(f"eval fsod: {c} is one of the checkpoint's classes: its trained row is removed and it is "
                  f"learned from the shots (the frozen layers were trained on it)", file=sys.stderr)
    train_imgs, _ = load_split(dataset, args.train_splits.split(","), keep=base + novel)
    eval_imgs, _ = load_split(dataset, args.eval_splits.split(","), keep=base + novel)
    if args.max_eval_images:
        eval_imgs = eval_imgs[: args.max_eval_images]
    checkpoints = sorted(args.checkpoints or [t for t in DEFAULT_CHECKPOINTS if t <= args.budget])
    if not checkpoints or checkpoints[-1] < args.budget:
        checkpoints.append(args.budget)
    settings = {"model_id": model_id(model), "base": base, "novel": novel, "budget_s": args.budget,
                "checkpoints_s": checkpoints, "arrival_s": args.arrival, "lr": args.lr, "batch": args.batch,
                "imprint": args.imprint, "fixed": args.fixed, "regression": args.regression, "clock": args.clock,
                "score_thresh": args.score_thresh, "mirror_shots": bool(args.mirror_shots),
                "imprint_blend": float(args.imprint_blend),
                "train_splits": args.train_splits, "eval_splits": args.eval_splits, "eval_images": len(eval_imgs)}
    records: list[dict] = []
    if args.resume:
        if not args.json:
            raise SystemExit("--resume needs --json (the results file to continue)")
        for path in (Path(args.json), Path(args.json + ".partial")):
            old = load_results(path)
            if old is not None:
                check_same(settings, old, str(path))
                have = {(r["seed"], r["shots"], r["method"]) for r in records}
                records += [r for r in old.get("runs", []) if (r["seed"], r["shots"], r["method"]) not in have]
        print(f"eval fsod: resuming with {len(records)} finished runs", file=sys.stderr)
    ec = build_eval_cache(model, eval_imgs)
    base_before = evaluate(model, ec, eval_imgs, last_layer(model), base)
    chosen = set(args.methods.split(","))
    pool = f"-pool{args.base_pool}" if args.base_pool else ""  # another method: its runs merge with the rest
    methods = (["tfa"] if "tfa" in chosen else []) + ([f"air-r{r:g}{pool}" for r in args.ratio] if "air" in chosen else []) \
        + (["imprint"] if "imprint" in chosen else [])
    cache = ShotCache(model, train_imgs, args.clock, args.mirror_shots)
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    done = {(r["seed"], r["shots"], r["method"]) for r in records}
    todo = [(sd, k, m) for sd in seeds for k in args.shots for m in methods if (sd, k, m) not in done]
    bar = ProgressBar(len(todo), "eval fsod")
    est = sum(args.budget for _, _, m in todo if m != "imprint")
    print(f"eval fsod: {len(todo)} runs, >= {est / 60:.0f} min of fine-tuning budget", file=sys.stderr)
    for seed in seeds:
        # the trainer's pool does not depend on K: one per seed, drawn as the K-shot base sets are
        shots_pool = ([s for c in base for s in k_shot_images(train_imgs, c, args.base_pool, seed + 1000)]
                      if args.base_pool else None)
        for k in args.shots:
            if all((seed, k, m) in done for m in methods):
                continue
            shots_novel = []
            per_class = {c: k_shot_images(train_imgs, c, k, seed) for c in novel}
            for j in range(max((len(v) for v in per_class.values()), default=0)):  # interleave classes
                shots_novel += [v[j] for v in per_class.values() if j < len(v)]
            shots_base = [s for c in base for s in k_shot_images(train_imgs, c, k, seed + 1000)]
            for m in methods:
                if (seed, k, m) in done:
                    continue
                r = run_method(m, model, ec, eval_imgs, shots_novel, shots_base, cache, novel, checkpoints, args, seed,
                               shots_pool if m.startswith("air-") else None)
                records.append({"seed": seed, "shots": k, "method": m, **r})
                bar.update(postfix=f"seed {seed} {k}-shot {m} AP50 {r['final']['AP50']:.1f}")
                # partial results survive an interrupted run (--resume continues from them)
                write_outputs(args, assemble(settings, records, base_before, " ".join(sys.argv), dataset), partial=True)
    bar.close()
    result = assemble(settings, records, base_before, " ".join(sys.argv), dataset)
    write_outputs(args, result)
    if args.json:
        Path(args.json + ".partial").unlink(missing_ok=True)
    return result
