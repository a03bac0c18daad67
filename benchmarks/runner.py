"""``airint bench`` / ``make bench``: speed figures into one JSON file (and a readable table).

Speed is measured here, not asserted in unit tests (timings flake on shared machines). Figures
that depend on the machine are also given as ratios measured in the same run.
"""
from __future__ import annotations

import datetime
import json
import os
import platform
import time
from pathlib import Path

import cv2
import numpy as np


def _machine(threads: int) -> dict:
    import torch

    return {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(), "python": platform.python_version(), "torch": torch.__version__,
            "torch_threads": threads, "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}


def bench_filter(cfg, frames: int = 200) -> dict:
    """Per-frame cost of the filter on the mission replay: JPEG decode, backbone, memory read + write.

    The steps are those of ``InterestScorer.score``, timed one by one, on a real stream (where
    the memory's attention is peaked, unlike the random-frame worst case of ``bench_memory``).
    """
    from shared.data.replay import replay_from_config
    from shared.vision.interest import InterestScorer

    replay = replay_from_config(cfg)
    jpegs = [cv2.imencode(".jpg", fr.image)[1].tobytes() for _, fr in zip(range(frames + 5), replay)]
    scorer = InterestScorer.from_config(cfg)
    rows = []
    for j in jpegs:
        t0 = time.perf_counter()
        img = cv2.imdecode(np.frombuffer(j, np.uint8), cv2.IMREAD_COLOR)
        t1 = time.perf_counter()
        x = scorer.backbone.encode(img)
        t2 = time.perf_counter()
        scorer.memory.read(x)
        scorer.memory.write(x)
        t3 = time.perf_counter()
        rows.append((t1 - t0, t2 - t1, t3 - t2))
    rows = np.array(rows[5:]) * 1000  # the first frames warm up allocators and FFT plans
    med = np.median(rows, axis=0)
    frame_ms = float(np.median(rows.sum(axis=1)))
    return {"frames": len(rows), "input_size": cfg.backbone.input_size, "memory_size": cfg.memory.size,
            "feature_shape": list(scorer.memory.shape), "stream": replay.description,
            "frame_ms_median": frame_ms, "frames_per_s": 1000.0 / frame_ms,
            "decode_ms_median": float(med[0]), "backbone_ms_median": float(med[1]),
            "memory_ms_median": float(med[2]), "memory_to_backbone": float(med[2] / med[1]),
            "target_frames_per_s": 20.0, "target_memory_to_backbone": 0.25}


def write_markdown(results: dict, path: Path) -> None:
    m, f = results["machine"], results["filter"]
    lines = ["# Benchmarks", "", f"Machine: {m['processor']}, {m['cpus']} CPUs, torch {m['torch']}, "
             f"{m['torch_threads']} torch thread(s), {m['date']}. Written by `make bench` "
             "(`bench/results.json` has every figure).", "",
             "| figure | value | target |", "|---|---|---|",
             f"| filter frames/s at {f['input_size']} px, mission replay (decode + backbone + memory, N={f['memory_size']}) "
             f"| {f['frames_per_s']:.1f} | >= {f['target_frames_per_s']:.0f} |",
             f"| backbone ms/frame | {f['backbone_ms_median']:.1f} | |",
             f"| memory read + write ms/frame on the replay, N={f['memory_size']} | {f['memory_ms_median']:.1f} "
             f"({f['memory_to_backbone']:.0%} of the backbone) | <= 25 % |"]
    for n, row in results["memory"].items():
        lines.append(f"| memory worst case (random {'x'.join(map(str, f['feature_shape']))} frames) at {n}: "
                     "read / write / read-then-write ms | "
                     f"{row['read_ms']:.1f} / {row['write_ms']:.1f} / {row['read_then_write_ms']:.1f} "
                     f"({row['ratio_to_backbone']:.0%} of the backbone) | |")
    n100 = results["memory"].get("N=100", {})
    if "naive_read_ms" in n100:
        lines.append(f"| read at N=100: brute-force shifts / FFT re-transforming every cube / cached spectra ms | "
                     f"{n100['naive_read_ms']:.0f} / {n100['uncached_fft_read_ms']:.0f} / {n100['read_ms']:.1f} | |")
    mi = results.get("mission")
    if mi:
        lines.append(f"| default mission ({mi['frames']} frames, {mi['interesting']} interesting): frames / JPEG bytes "
                     f"the filter sends of all | {mi['send_ratio']:.3f} / {mi['bytes_ratio']:.3f} | |")
        if "aucop" in mi:
            a, r = mi["aucop"], mi["aucop_random"]
            lines.append("| default mission AUC-OP delta 1 / 2 / 4: memory filter (random scores, mean of 20) | "
                         + " / ".join(f"{a[k]:.3f}" for k in a) + " (" + " / ".join(f"{r[k]:.3f}" for k in a)
                         + ") | |")
    d = results.get("detector", {})
    if "skipped" in d:
        lines.append(f"| detector | skipped: {d['skipped']} | |")
    elif d:
        unfolded = d.get("detector_fps_320_1thread_unfolded")
        fs = d.get("frame_size")
        frames = f"{fs[0]}x{fs[1]} camera frames" if fs else "the photos"
        lines += [f"| detector frames/s on {frames} (model input: {d['input_size']} px short side), 1 thread "
                  f"(BatchNorms folded, as on the robot; not folded) | {d['detector_fps_320_1thread']:.1f}"
                  + (f" ({unfolded:.1f})" if unfolded else "") + " | >= 4 |",
                  *([f"| the same with a taught class (folded; a crop model then embeds "
                     f"{d.get('detector_crops_per_frame_taught_class', 0)} crops a frame) | {t:.1f} | >= 4 |"]
                    if (t := d.get("detector_fps_320_1thread_taught_class")) else []),
                  f"| last-layer fine-tuning it/s: cached box-head features / full forward passes | "
                  f"{d['finetune_it_per_s']:.0f} / {d['full_forward_it_per_s']:.1f} | |",
                  "| annotation -> robot-side box of the new class on one of its instances (IoU >= 0.5), s "
                  f"(first box of it anywhere; head on the robot) | {_seconds(d['annotation_to_detection_s'])} "
                  f"({_seconds(d.get('annotation_to_any_box_s'))}; {d['annotation_to_robot_head_s']:.2f}) | <= 15 |",
                  *([f"| the same for each class the checkpoint was not trained on, from its own first training "
                     f"photo on its own held-out photos | "
                     + "; ".join(f"{c} {_seconds(v['annotation_to_detection_s'])} "
                                 f"({_seconds(v['annotation_to_any_box_s'])}; {v['annotation_to_robot_head_s']:.2f})"
                                 for c, v in by.items()) + " | <= 15 |"]
                    if (by := d.get("annotation_to_detection_by_class")) else []),
                  *([f"| the same with the bare imprint as the first head (trainer.first_head_iters = 0; it "
                     f"scores about half the frames without the class high, so its calibrated threshold is about 1, "
                     f"docs/detector.md) | "
                     f"{_seconds(b['annotation_to_detection_s'])} ({_seconds(b['annotation_to_any_box_s'])}; "
                     f"{b['annotation_to_robot_head_s']:.2f}) | |"] if (b := d.get("bare_imprint")) else []),
                  f"| head payload bytes as sent (now / 20 taught classes; a whole 20-class layer) | "
                  f"{d['head_payload_bytes']} / {d['head_payload_bytes_20_classes']}"
                  + (f"; {w}" if (w := d.get("head_payload_bytes_20_classes_whole")) else "") + " | <= 1 MB |"]
    li = results.get("link")
    if li and "skipped" in li:
        lines.append(f"| link bytes by key | skipped: {li['skipped']} | |")
    elif li:
        ratio = li["link_to_scene_bytes"]
        lines.append(f"| link bytes / the scenes' JPEG bytes, short mission ({li['mission']}; {li['scenes']} scenes) | "
                     + (f"{ratio:.2f}" if ratio is not None else "–") + f" | <= {li['budget']} |")
        for row in li["by_key"]:
            what = f"`{row['key']}`" if row["key"] else row["name"]
            n = f", {row['messages']} messages" if row["messages"] is not None else ""
            lines.append(f"| link bytes {row['direction']}: {what} | {row['bytes'] / 1e3:.1f} kB{n} | |")
    pr = results.get("protocol")
    if pr:  # benchmarks/protocol.py: our declaration first, then the libraries it was chosen against
        (_, ours), *others = pr["candidates"].items()
        libs = "; ".join(name.split(" (")[0] for name, _ in others)
        for op, what in (("decode", "decode"), ("encode", "encode (with its check)")):
            lines.append(f"| wire {what} us, scene ({pr['scene_payload_bytes'] // 1000} kB) / frame: "
                         f"shared/wire/protocol.py ({libs}) | {_us_pair(ours, op)} "
                         f"({'; '.join(_us_pair(row, op) for _, row in others)}) | |")
    path.write_text("\n".join(lines) + "\n")


def bench_mission(cfg, max_frames: int = 0) -> dict:
    """The default mission offline: the filter's scores and selection over the whole replay.

    Bandwidth as the paper's Table IV counts it: frames and JPEG bytes the filter would send of
    all the camera's; AUC-OP (delta 1, 2, 4) against the replay's ground truth, beside the mean of
    20 random score sequences. ``airint eval mission`` measures the same over the real link.
    """
    from shared.data.replay import replay_from_config
    from eval.aucop import DEFAULT_DELTAS, delta_key, online_precision_curves
    from shared.vision.interest import InterestScorer
    from eval.mission.report import random_baseline
    from shared.vision.selection import make_selector

    replay = replay_from_config(cfg)
    f = cfg.filter
    scorer = InterestScorer.from_config(cfg)
    select = make_selector(f.threshold_mode, f.threshold, f.target_ratio, f.ratio_window, f.warmup_frames)
    scores, sent, frame_bytes, sent_bytes = [], 0, 0, 0
    for i, fr in enumerate(replay):
        if max_frames and i >= max_frames:
            break
        jpeg = len(cv2.imencode(".jpg", fr.image)[1])
        s = scorer.score(fr.image).score
        chosen = select(s)
        scores.append(s)
        frame_bytes += jpeg
        sent += chosen
        sent_bytes += jpeg if chosen else 0
    n = len(scores)
    gt = sorted(g for g in replay.interesting_frames() if g < n)
    out = {"stream": replay.description, "frames": n, "interesting": len(gt), "sent": sent,
           "send_ratio": sent / max(n, 1), "bytes_ratio": sent_bytes / max(frame_bytes, 1)}
    if gt:
        curves = online_precision_curves(np.asarray(scores, float), gt, DEFAULT_DELTAS, tol=1)
        out["aucop"] = {delta_key(d): float(c.mean()) for d, c in zip(DEFAULT_DELTAS, curves)}
        out["aucop_random"] = random_baseline(gt, n, DEFAULT_DELTAS)["mean"]
    return out


def bench_link(cfg, quick: bool = False) -> dict:
    """What crosses the radio link, by key expression, on a short real mission (clean link): the
    services as processes, the link relay between the robot peers and the base router, the simulated operator, as
    ``airint eval mission --quick`` runs them (``eval/mission/runner.py``), without the AP part.
    Returns the link's bytes per key, the scenes' JPEG bytes and their ratio (budget ≤ 1.3)."""
    import tempfile

    from eval.mission.report import LINK_BUDGET, analyse_run
    from eval.mission.runner import QUICK, run_once
    from shared.paths import aquarium_dir, base_checkpoint

    ckpt = base_checkpoint(cfg.detector.checkpoint)
    if not aquarium_dir().exists():
        return {"skipped": f"needs the aquarium data set at {aquarium_dir()}"}
    if not ckpt.exists():
        return {"skipped": f"needs the base detector checkpoint {ckpt}"}
    opts = {**QUICK, "max_images": 10 if quick else QUICK["max_images"], "dataset": str(aquarium_dir()),
            "link": "clean", "k": 1, "seed": 0, "ratio": cfg.trainer.ratio, "target_ratio": None, "detector": True,
            "why_no_detector": "", "checkpoint": str(ckpt), "quick": True, "startup_timeout": 120.0,
            "drain_timeout": 120.0}
    with tempfile.TemporaryDirectory(prefix="bench-link-") as tmp:
        record = run_once("bench-link", Path(tmp) / "run", opts, cfg)
    b = analyse_run(record)["bandwidth"]
    return {"mission": f"{opts['max_images']} aquarium images x {opts['passes']} passes at {opts['fps']:g} fps, "
                       "clean link, k = 1, seed 0", "mission_s": round(record.get("mission_s", 0.0), 1),
            "scenes": b["scenes_stored"], "scene_bytes": b["scene_bytes"], "link_bytes": b.get("link_bytes"),
            "link_to_scene_bytes": b.get("link_to_scene_bytes"), "budget": LINK_BUDGET,
            "by_key": b.get("link_by_key", []), "notes": record.get("notes", [])}


def _us_pair(row: dict, op: str) -> str:
    return f"{row[f'scene_{op}_us']:.1f} / {row[f'frame_{op}_us']:.1f}"


def _seconds(v) -> str:
    return "none in 60 s" if v is None else f"{v:.2f}"


def main(cfg, out: str, quick: bool = False) -> int:
    from services.runtime import limit_threads
    from benchmarks.memory import bench_memory

    threads = cfg.runtime.torch_threads
    limit_threads(threads)
    results = {"machine": _machine(threads)}
    print("bench: filter frames/s ...", flush=True)
    results["filter"] = bench_filter(cfg, frames=40 if quick else 200)
    print("bench: memory read/write ...", flush=True)
    c, h, w = results["filter"]["feature_shape"]  # the cube the filter really stores
    mem = bench_memory(sizes=(100, 500, 1000), c=c, h=h, w=w, repeats=5 if quick else 20,
                       naive_repeats=1 if quick else 3)
    backbone_ms = results["filter"]["backbone_ms_median"]
    for row in mem.values():
        row["ratio_to_backbone"] = row["read_then_write_ms"] / backbone_ms
    results["memory"] = mem
    print("bench: default mission (filter offline over the replay) ...", flush=True)
    results["mission"] = bench_mission(cfg, max_frames=300 if quick else 0)
    print("bench: detector ...", flush=True)
    from benchmarks.detector import bench_detector
    results["detector"] = bench_detector(quick=quick)
    print("bench: the link's bytes by key on a short mission ...", flush=True)
    results["link"] = bench_link(cfg, quick=quick)
    print("bench: protocol encode/decode ...", flush=True)
    from benchmarks.protocol import bench_protocol
    results["protocol"] = bench_protocol(budget_s=1.0 if quick else 2.5)
    out_path = Path(out)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(json.dumps(results, indent=2) + "\n")
    write_markdown(results, out_path.with_name("README.md"))
    print(json.dumps(results, indent=2))
    print(f"bench: wrote {out_path} and {out_path.with_name('README.md')}")
    return 0
