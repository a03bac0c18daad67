"""The mission evaluation's maths and report: per-frame scores -> AUC-OP, bandwidth, detector timeline.

Pure functions over what a run recorded (``eval/mission/runner.py`` records it): no network,
no processes. :func:`analyse_run` turns one run's record into its tables; :func:`write_report`
writes all runs' tables as markdown + JSON, the PNG plots (matplotlib, Agg) and ``summary.md``.

Recorded per run (a JSON-ready dict):

* ``frames`` (mission length in camera frames), ``pass_len`` (frames of one pass of the replay),
  ``ground_truth`` (interesting frame indices over the whole mission);
* ``scores``: the filter's :class:`~shared.wire.protocol.FrameScore` messages (``seq``, ``memory``,
  ``fused``, ``count``), one per frame it scored, as the run recorded them off the bus (frames it
  skipped have none, and a lost message leaves a gap in ``count``; both take the previous frame's
  score, see :func:`dense_scores`, and :func:`score_coverage` counts them);
* ``counters`` (the filter's Status counters at the end), ``frame_bytes`` (JPEG bytes of every
  camera frame), ``scene_bytes``/``scenes_stored`` (what the base stored), ``link`` (the link
  emulator's byte counters, if there was one);
* ``decisions`` (the simulated operator's), ``detections`` (robot-side: the detector's
  :class:`~shared.wire.protocol.Detections` messages), ``ap`` (novel-class AP per head version:
  ``{t, version, AP, AP50, per_class}``), ``t0`` (unix time the camera started).

``scores`` and ``detections`` hold the messages themselves, or (in ``record.json``) their fields
as maps; :func:`messages` turns either into messages.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np

from eval.aucop import DEFAULT_DELTAS, delta_key, online_precision_curves
from shared.detection.boxes import on_instance
from shared.wire.protocol import Detections, FrameScore, Message

__all__ = ["messages", "dense_scores", "score_coverage", "mission_ground_truth", "responsivity", "random_baseline",
           "bandwidth", "detection_delays", "analyse_run", "markdown_tables", "write_report"]


def messages(cls: type[Message], rows: Iterable) -> list:
    """A record's ``cls`` messages: the messages themselves, or their fields as maps (``record.json``)."""
    return [r if isinstance(r, cls) else cls(**r) for r in rows]


# ---------------------------------------------------------------------------------------------
# Scores
# ---------------------------------------------------------------------------------------------
def dense_scores(scores: Iterable[FrameScore | Mapping], frames: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-frame ``(memory, fused, scored)`` arrays of length ``frames`` from the filter's scores.

    The filter takes the latest frame only, so under load it skips some; a skipped frame (or one
    whose score message was lost) takes the score of the last scored frame before it (what the
    robot believed at that moment), frames before the first scored one score 0. ``scored`` marks
    the frames that have a score. Scores outside ``[0, frames)`` are ignored; a repeated frame
    keeps its last score.
    """
    memory, fused = np.full(frames, np.nan), np.full(frames, np.nan)
    for s in messages(FrameScore, scores):
        if 0 <= s.seq < frames:
            memory[s.seq], fused[s.seq] = s.memory, s.fused
    scored = ~np.isnan(memory)
    for arr in (memory, fused):
        last = 0.0
        for i in range(frames):
            if np.isnan(arr[i]):
                arr[i] = last
            else:
                last = arr[i]
    return memory, fused, scored


def score_coverage(scores: Iterable[FrameScore | Mapping], frames: int, frames_scored: int = 0) -> dict:
    """How many of the mission's ``frames`` have no score, and why: ``{"scored", "skipped", "lost"}``.

    ``lost``: frames the filter scored whose message never reached the recorder (a gap in
    ``count``, or ``frames_scored``, the filter's last reported counter, above the last count
    received); ``skipped``: frames the filter never scored (under load it takes the latest frame
    only). The filter scores frames in camera order, so the messages lost between two received ones
    were for the frames between theirs; where that reaches past the mission's last frame, at most
    the frames left before the end count.
    """
    rows = messages(FrameScore, scores)
    seq_of = {s.count: s.seq for s in rows}
    total = max([int(frames_scored), *seq_of])
    lost, last_n, last_seq = 0, 0, -1
    for n, seq in [*sorted(seq_of.items()), (total + 1, None)]:
        lost += min(n - last_n - 1, max(0, frames - 1 - last_seq))
        last_n, last_seq = n, seq
    scored = len({s.seq for s in rows if 0 <= s.seq < frames})
    lost = min(lost, frames - scored)
    return {"scored": scored, "skipped": frames - scored - lost, "lost": lost}


def mission_ground_truth(single_pass: Sequence[int], pass_len: int, frames: int) -> list[int]:
    """Interesting frames of a mission that plays a replay of ``pass_len`` frames repeatedly."""
    if pass_len <= 0:
        raise ValueError(f"pass_len must be > 0, got {pass_len}")
    out = []
    for p in range(math.ceil(frames / pass_len)):
        out += [p * pass_len + g for g in single_pass if p * pass_len + g < frames]
    return out


# ---------------------------------------------------------------------------------------------
# AUC-OP (the paper's Table III)
# ---------------------------------------------------------------------------------------------
def random_baseline(gt: Sequence[int], frames: int, deltas: Sequence[float] = DEFAULT_DELTAS, draws: int = 20,
                    seed: int = 0, tol: int = 1) -> dict:
    """AUC-OP of uniform random scores: mean and std over ``draws`` sequences."""
    rng = np.random.default_rng(seed)
    vals = np.array([online_precision_curves(rng.random(frames), gt, deltas, tol=tol).mean(axis=1)
                     for _ in range(draws)])
    keys = [delta_key(d) for d in deltas]
    return {"mean": dict(zip(keys, vals.mean(axis=0).tolist())), "std": dict(zip(keys, vals.std(axis=0).tolist())),
            "draws": draws}


def responsivity(gt: Sequence[int], scores: Mapping[str, np.ndarray], deltas: Sequence[float] = DEFAULT_DELTAS,
                 random_draws: int = 20, seed: int = 0, tol: int = 1) -> dict:
    """AUC-OP of each named score sequence against ``gt``, with the curves and a random baseline.

    Returns ``{"aucop": {name: {delta: v}}, "curves": {name: {delta: [R+1 points]}},
    "random": {"mean": {...}, "std": {...}}, "frames": L, "interesting": |gt|}``;
    ``None`` if ``gt`` is empty (AUC-OP is undefined then).
    """
    gt = sorted(set(int(g) for g in gt))
    if not gt:
        return None
    keys = [delta_key(d) for d in deltas]
    frames = len(next(iter(scores.values())))
    out = {"aucop": {}, "curves": {}, "frames": frames, "interesting": len(gt)}
    for name, s in scores.items():
        c = online_precision_curves(np.asarray(s, float), gt, deltas, tol=tol)
        out["aucop"][name] = {k: float(row.mean()) for k, row in zip(keys, c)}
        out["curves"][name] = {k: row.tolist() for k, row in zip(keys, c)}
    out["random"] = random_baseline(gt, frames, deltas, random_draws, seed, tol)
    return out


# ---------------------------------------------------------------------------------------------
# Bandwidth (the paper's Table IV)
# ---------------------------------------------------------------------------------------------
#: Issue 17's budget: everything that crosses the radio link, at most this many times the scenes' JPEG bytes.
LINK_BUDGET = 1.3


def link_by_key(link: Mapping, keys: Mapping[str, Mapping], detector: Mapping | None = None) -> list[dict]:
    """The link's bytes split by what carried them: one row per key expression (payload bytes, as
    counted where they arrived), head query replies (the detector's ``head_reply_bytes``) and the
    rest of each direction (zenoh's framing, declarations, keep-alives, liveliness and the routers'
    ping), from the emulator's ``bytes_up`` / ``bytes_down``."""
    rows = [{"name": name, "direction": k["direction"], "key": k["key"], "messages": int(k["messages"]),
             "bytes": int(k["bytes"])} for name, k in sorted(keys.items(), key=lambda kv: (kv[1]["direction"], kv[0]))]
    replies = int((detector or {}).get("head_reply_bytes", 0))
    if replies:
        rows.append({"name": "head (query replies)", "direction": "down", "key": "", "messages": None, "bytes": replies})
    for direction in ("up", "down"):
        total = link.get(f"bytes_{direction}")
        if total is None:
            continue
        payload = sum(r["bytes"] for r in rows if r["direction"] == direction)
        rows.append({"name": "framing, declarations, keep-alive, ping", "direction": direction, "key": "",
                     "messages": None, "bytes": max(0, int(total) - payload)})
    return rows


def bandwidth(frames: int, frame_bytes: int, counters: Mapping, scenes_stored: int, scene_bytes: int,
              link: Mapping | None = None, link_keys: Mapping | None = None, detector: Mapping | None = None) -> dict:
    """Scenes and bytes that crossed the link against every camera frame (and, with ``link_keys``,
    the link's bytes by key expression against :data:`LINK_BUDGET`)."""
    sent = int(counters.get("sent", 0))
    out = {"frames": int(frames), "frames_scored": int(counters.get("frames_scored", 0)),
           "frames_skipped": int(counters.get("frames_skipped", 0)),
           "selected": int(counters.get("selected", 0)), "sent": sent, "resent": int(counters.get("resent", 0)),
           "acked": int(counters.get("acked", 0)), "evicted": int(counters.get("evicted", 0)),
           "scenes_stored": int(scenes_stored), "frame_bytes": int(frame_bytes), "scene_bytes": int(scene_bytes),
           "scene_ratio": scenes_stored / frames if frames else 0.0,
           "byte_ratio": scene_bytes / frame_bytes if frame_bytes else 0.0}
    if link:
        out["link_bytes"] = int(link.get("bytes_delivered", 0))
        out["link_bytes_dropped"] = int(link.get("bytes_dropped", 0))
        out["link_byte_ratio"] = out["link_bytes"] / frame_bytes if frame_bytes else 0.0
        out["link_to_scene_bytes"] = out["link_bytes"] / scene_bytes if scene_bytes else None
        if link_keys:
            out["link_by_key"] = link_by_key(link, link_keys, detector)
    return out


# ---------------------------------------------------------------------------------------------
# Detector: annotation -> first robot-side detection
# ---------------------------------------------------------------------------------------------
def detection_delays(decisions: Sequence[Mapping], detections: Iterable[Detections | Mapping], novel: Iterable[str],
                     frame_truth: Mapping[str, Sequence] | None = None) -> list[dict]:
    """For every annotated box class of ``novel`` (each annotation that carried it), the first
    robot-side detection of that class by a human-informed head after the verdict was stored
    (``delay_s``; None if none), and the first whose box lies on an instance of it (IoU >= 0.5 with
    a ground-truth box of that frame: ``on_object_delay_s``; None if none, or without
    ``frame_truth``).

    ``detections``: the detector's messages (the detector's ``stamp``, the frame's ``seq``,
    ``head_version``; only boxes of its ``informed`` classes count); ``frame_truth``:
    ``{"frame_seq": [[x1, y1, x2, y2, class], ...]}``.
    """
    novel = set(novel)
    dets = sorted(messages(Detections, detections), key=lambda x: x.stamp)
    judged = frame_truth is not None

    def informed(x: Detections, label: str) -> list:
        return [b for b in x.boxes if b["label"] == label and label in x.informed]

    def on_object(x: Detections, label: str) -> bool:
        gt = [g[:4] for g in frame_truth.get(str(x.seq), []) if g[4] == label]
        return any(on_instance(b["box"], gt) for b in informed(x, label))

    rows = []
    for d in decisions:
        if d.get("verdict") != "interesting":
            continue
        for label in sorted({b["label"] for b in d.get("boxes", [])} & novel):
            after = [x for x in dets if x.stamp > d["decided"] and informed(x, label)]
            hit = after[0] if after else None
            right = next((x for x in after if on_object(x, label)), None) if judged else None
            rows.append({"class": label, "scene_id": d["scene_id"], "frame_seq": d["frame_seq"],
                         "annotated_at": d["decided"], "detected_at": hit.stamp if hit else None,
                         "delay_s": (hit.stamp - d["decided"]) if hit else None,
                         "detected_frame": hit.seq if hit else None,
                         "head_version": hit.head_version if hit else None,
                         "judged": judged,
                         "on_object_delay_s": (right.stamp - d["decided"]) if right else None,
                         "on_object_frame": right.seq if right else None,
                         "detections_after": len(after),
                         "on_object_after": sum(on_object(x, label) for x in after) if judged else None})
    return rows


# ---------------------------------------------------------------------------------------------
# One run
# ---------------------------------------------------------------------------------------------
def analyse_run(run: Mapping, deltas: Sequence[float] = DEFAULT_DELTAS, random_draws: int = 20) -> dict:
    """Tables of one recorded run (see the module docstring for the record's fields)."""
    frames, pass_len = int(run["frames"]), int(run["pass_len"])
    memory, fused, scored = dense_scores(run["scores"], frames)
    gt = [g for g in run["ground_truth"] if g < frames]
    seed = int(run.get("params", {}).get("seed", 0))
    resp = {"whole": responsivity(gt, {"memory": memory, "fused": fused}, deltas, random_draws, seed)}
    passes = math.ceil(frames / pass_len)
    if passes > 1:
        for p in range(passes):
            lo, hi = p * pass_len, min(frames, (p + 1) * pass_len)
            g = [x - lo for x in gt if lo <= x < hi]
            resp[f"pass {p + 1}"] = responsivity(g, {"memory": memory[lo:hi], "fused": fused[lo:hi]}, deltas,
                                                 random_draws, seed)
    decisions = run.get("decisions", [])
    verdicts = {"interesting": sum(d["verdict"] == "interesting" for d in decisions),
                "uninteresting": sum(d["verdict"] == "uninteresting" for d in decisions),
                "boxes": sum(len(d.get("boxes", [])) for d in decisions),
                "correct": sum((d["verdict"] == "interesting") == bool(d.get("truth_classes")) for d in decisions)}
    novel = run.get("novel_classes", [])
    return {"name": run["name"], "params": dict(run.get("params", {})),
            "scored_fraction": float(scored.mean()) if frames else 0.0,
            "score_coverage": score_coverage(run["scores"], frames, run.get("counters", {}).get("frames_scored", 0)),
            "responsivity": resp,
            "bandwidth": bandwidth(frames, run.get("frame_bytes", 0), run.get("counters", {}),
                                   run.get("scenes_stored", 0), run.get("scene_bytes", 0), run.get("link"),
                                   run.get("link_keys"), run.get("detector_counters")),
            "verdicts": verdicts,
            "ap": list(run.get("ap", [])),
            "delays": detection_delays(decisions, run.get("detections", []), novel, run.get("frame_truth"))
            if novel else [],
            "notes": list(run.get("notes", []))}


# ---------------------------------------------------------------------------------------------
# Tables
# ---------------------------------------------------------------------------------------------
def condensed_ap(rows: Sequence[Mapping], min_change: float = 0.5) -> list[Mapping]:
    """The AP rows worth a table line: the first, each new class set, each AP50 change of at least
    ``min_change`` points since the last shown row, and the last (the JSON keeps them all)."""
    out = []
    for i, a in enumerate(rows):
        if (not out or i == len(rows) - 1 or a.get("classes") != out[-1].get("classes")
                or abs(a["AP50"] - out[-1]["AP50"]) >= min_change):
            out.append(a)
    return out


def _f(v, nd=3) -> str:
    return "–" if v is None else f"{v:.{nd}f}"


def markdown_tables(results: Sequence[Mapping], deltas: Sequence[float] = DEFAULT_DELTAS) -> dict[str, str]:
    """``{"responsivity", "bandwidth", "detector", "delays"}`` markdown tables over all runs."""
    keys = [delta_key(d) for d in deltas]
    head = " | ".join(f"δ={k}" for k in keys)
    lines = [f"| run | part | frames | interesting | score | {head} |",
             "|---|---|---:|---:|---|" + "---:|" * len(keys)]
    for r in results:
        for part, t in r["responsivity"].items():
            if t is None:
                lines.append(f"| {r['name']} | {part} | | 0 | (no interesting frame: AUC-OP undefined) |" + " |" * len(keys))
                continue
            for name, label in (("memory", "memory only"), ("fused", "memory + detector")):
                vals = " | ".join(_f(t["aucop"][name][k]) for k in keys)
                lines.append(f"| {r['name']} | {part} | {t['frames']} | {t['interesting']} | {label} | {vals} |")
            vals = " | ".join(f"{t['random']['mean'][k]:.3f} ± {t['random']['std'][k]:.3f}" for k in keys)
            lines.append(f"| {r['name']} | {part} | {t['frames']} | {t['interesting']} | random | {vals} |")
    resp = "\n".join(lines)

    lines = ["| run | frames | scored | selected | sent (re-sent) | scenes stored | scenes/frames | frame MB | scene MB "
             "| bytes ratio | link MB |", "|---|" + "---:|" * 10]
    for r in results:
        b = r["bandwidth"]
        link = f"{b['link_bytes'] / 1e6:.2f}" if "link_bytes" in b else "– (one router)"
        lines.append(f"| {r['name']} | {b['frames']} | {b['frames_scored']} | {b['selected']} | {b['sent']} ({b['resent']}) "
                     f"| {b['scenes_stored']} | {b['scene_ratio']:.3f} | {b['frame_bytes'] / 1e6:.2f} "
                     f"| {b['scene_bytes'] / 1e6:.2f} | {b['byte_ratio']:.3f} | {link} |")
    bw = "\n".join(lines)

    lines = ["| run | direction | what | key expression | messages | kB | share of link bytes |",
             "|---|---|---|---|---:|---:|---:|"]
    for r in results:
        b = r["bandwidth"]
        if "link_by_key" not in b:
            continue
        for row in b["link_by_key"]:
            share = row["bytes"] / b["link_bytes"] if b["link_bytes"] else 0.0
            msgs = "" if row["messages"] is None else row["messages"]
            key = f"`{row['key']}`" if row["key"] else ""
            lines.append(f"| {r['name']} | {row['direction']} | {row['name']} | {key} "
                         f"| {msgs} | {row['bytes'] / 1e3:.1f} | {share:.1%} |")
        ratio = b.get("link_to_scene_bytes")
        verdict = "–" if ratio is None else f"{ratio:.2f} × the scenes' JPEG bytes (budget ≤ {LINK_BUDGET}: " + \
            ("met" if ratio <= LINK_BUDGET else "**not met**") + ")"
        lines.append(f"| {r['name']} | both | **link total** | | | {b['link_bytes'] / 1e3:.1f} | {verdict} |")
    by_key = "\n".join(lines) if len(lines) > 2 else ""

    lines = ["| run | t (s) | head version | novel AP | novel AP50 | per class AP50 |", "|---|---:|---:|---:|---:|---|"]
    for r in results:
        if not r["ap"]:
            lines.append(f"| {r['name']} | | | – | – | no head applied (no detector in this run, or no novel box) |")
        for a in condensed_ap(r["ap"]):
            pc = ", ".join(f"{c} {v['AP50']:.1f}" for c, v in a.get("per_class", {}).items())
            lines.append(f"| {r['name']} | {a['t']:.1f} | {a['version']}{'' if a.get('applied', True) else ' (not applied)'} "
                         f"| {a['AP']:.1f} | {a['AP50']:.1f} | {pc} |")
    det = "\n".join(lines)

    lines = ["| run | class | scene | annotated (frame) | first robot detection (frame) | delay (s) | head "
             "| first on an instance (frame) | delay (s) | frames with the class detected: on an instance / all |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in results:
        if not r["delays"]:
            why = "no novel-class annotation" if r["params"].get("detector", True) else "no detector in this run"
            lines.append(f"| {r['name']} | – | | | | | ({why}) | | | |")
        for d in r["delays"]:
            judged = d.get("judged", False)
            right = (d["on_object_frame"] if d["on_object_frame"] is not None else "none") if judged else "–"
            share = f"{d['on_object_after']} / {d['detections_after']}" if judged else f"– / {d.get('detections_after', '–')}"
            lines.append(f"| {r['name']} | {d['class']} | {d['scene_id']} | {d['frame_seq']} "
                         f"| {d['detected_frame'] if d['detected_frame'] is not None else 'not detected'} "
                         f"| {_f(d['delay_s'], 1)} | {d['head_version'] if d['head_version'] is not None else '–'} "
                         f"| {right} | {_f(d.get('on_object_delay_s'), 1)} | {share} |")
    delays = "\n".join(lines)
    return {"responsivity": resp, "bandwidth": bw, "link_by_key": by_key, "detector": det, "delays": delays}


# ---------------------------------------------------------------------------------------------
# Plots and the report directory
# ---------------------------------------------------------------------------------------------
def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def plot_curves(result: Mapping, path: Path, deltas: Sequence[float] = DEFAULT_DELTAS) -> Path:
    """Online-precision curves (whole mission) of memory vs fused, per δ."""
    plt = _plt()
    t = result["responsivity"]["whole"]
    fig, axes = plt.subplots(1, len(deltas), figsize=(4 * len(deltas), 3.2), squeeze=False)
    for ax, d in zip(axes[0], deltas):
        k = delta_key(d)
        if t is not None:
            for name, style in (("memory", "-"), ("fused", "--")):
                c = t["curves"][name][k]
                x = np.linspace(0, 1, len(c))
                ax.plot(x, c, style, label=f"{name} ({t['aucop'][name][k]:.3f})")
            ax.axhline(t["random"]["mean"][k], color="grey", lw=0.8, label=f"random ({t['random']['mean'][k]:.3f})")
        ax.set_title(f"δ = {k}")
        ax.set_xlabel("window / sequence length")
        ax.set_ylim(0, 1.02)
        ax.legend(fontsize=7)
    axes[0][0].set_ylabel("online precision")
    fig.suptitle(result["name"], fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_scores(run: Mapping, path: Path) -> Path:
    """Memory and fused score over the mission, ground-truth frames shaded, the operator's verdicts marked."""
    plt = _plt()
    frames = int(run["frames"])
    memory, fused, _ = dense_scores(run["scores"], frames)
    fig, ax = plt.subplots(figsize=(10, 3))
    for g in run["ground_truth"]:
        if g < frames:
            ax.axvspan(g - 0.5, g + 0.5, color="gold", alpha=0.35, lw=0)
    ax.plot(memory, lw=0.8, label="memory")
    ax.plot(fused, lw=0.8, ls="--", label="memory + detector")
    for d in run.get("decisions", []):
        if d["frame_seq"] < frames:
            ax.plot(d["frame_seq"], 1.02, "v", ms=4, color="tab:green" if d["verdict"] == "interesting" else "tab:red")
    for p in range(1, math.ceil(frames / int(run["pass_len"]))):
        ax.axvline(p * int(run["pass_len"]), color="k", lw=0.6)
    ax.set_xlabel("camera frame (yellow: ground truth; ▼ verdicts: green I, red N)")
    ax.set_ylabel("score")
    ax.set_ylim(0, 1.06)
    ax.legend(fontsize=7, loc="lower right")
    ax.set_title(run["name"], fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_ap(results: Sequence[Mapping], path: Path) -> Path:
    """Novel-class AP50 of the robot's head over mission time, one line per run."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3.2))
    for r in results:
        if r["ap"]:
            ax.step([a["t"] for a in r["ap"]], [a["AP50"] for a in r["ap"]], where="post", marker="o", ms=3,
                    label=r["name"])
    ax.set_xlabel("mission time (s)")
    ax.set_ylabel("novel-class AP50 (held-out)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _mean_std(vals: Sequence[float]) -> str:
    v = np.asarray([x for x in vals if x is not None], float)
    if not len(v):
        return "–"
    return f"{v.mean():.3f}" + (f" ± {v.std():.3f}" if len(v) > 1 else "")


def summary_over_seeds(results: Sequence[Mapping], deltas: Sequence[float] = DEFAULT_DELTAS) -> str:
    """One row per setting (link, k, r, ...; every parameter but the seed): AUC-OP of the whole
    mission and of its last pass, memory only vs fused vs random, and the bandwidth ratios,
    as mean ± std over the seeds."""
    keys = [delta_key(d) for d in deltas]
    groups: dict = {}
    for r in results:
        p = {k: v for k, v in r["params"].items() if k != "seed"}
        groups.setdefault(json.dumps(p, sort_keys=True, default=str), []).append(r)
    d = " / ".join(f"δ={k}" for k in keys)
    lines = [f"| link | k | r | seeds | part | memory only ({d}) | memory + detector | random | scenes / frames "
             "| bytes sent / camera bytes | link bytes / camera bytes |",
             "|---|---:|---:|---:|---|---|---|---|---:|---:|---:|"]
    for rs in groups.values():
        p = rs[0]["params"]
        passes = {k for r in rs for k in r["responsivity"] if k.startswith("pass ")}
        parts = ["whole"] + sorted(passes, key=lambda k: int(k.split()[1]))[-1:]
        for part in parts:
            resp = [r["responsivity"].get(part) for r in rs if r["responsivity"].get(part)]
            if not resp:
                continue

            def col(name):
                return " / ".join(_mean_std([x["aucop"][name][k] for x in resp if name in x["aucop"]]) for k in keys)

            rnd = " / ".join(_mean_std([x["random"]["mean"][k] for x in resp]) for k in keys)
            bw = [r["bandwidth"] for r in rs]
            lines.append(f"| {p.get('link', '–')} | {p.get('k', '–')} | {p.get('ratio', '–')} | {len(rs)} | {part} "
                         f"| {col('memory')} | {col('fused')} | {rnd} "
                         f"| {_mean_std([b.get('scene_ratio') for b in bw]) if part == 'whole' else ''} "
                         f"| {_mean_std([b.get('byte_ratio') for b in bw]) if part == 'whole' else ''} "
                         f"| {_mean_std([b.get('link_byte_ratio') for b in bw]) if part == 'whole' else ''} |")
    return "\n".join(lines)


def _unscored(c: Mapping) -> str:
    """The frames without a score, in words (both kinds take the previous frame's score)."""
    return (f"frames without a score: {c['skipped']} skipped by the filter under load, {c['lost']} whose score "
            f"message was lost (both take the previous frame's score)")


def write_report(out: str | Path, runs: Sequence[Mapping], deltas: Sequence[float] = DEFAULT_DELTAS,
                 header: str = "") -> dict:
    """Analyse every run and write ``tables.json``, ``*.md`` tables, PNGs and ``summary.md`` into ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    results = [analyse_run(r, deltas) for r in runs]
    tables = markdown_tables(results, deltas)
    tables["over_seeds"] = summary_over_seeds(results, deltas)
    for name, text in tables.items():
        (out / f"{name}.md").write_text(text + "\n")
    (out / "tables.json").write_text(json.dumps(results, indent=1, default=float))
    plots = []
    for run, res in zip(runs, results):
        plots.append(plot_curves(res, out / f"aucop_{run['name']}.png").name)
        plots.append(plot_scores(run, out / f"scores_{run['name']}.png").name)
    if any(r["ap"] for r in results):
        plots.append(plot_ap(results, out / "ap_over_time.png").name)
    notes = sorted({n for r in results for n in r["notes"]})
    summary = [f"# Mission evaluation\n", header.strip() + "\n" if header else "",
               "## Over the seeds (mean ± std)\n",
               "AUC-OP of the whole mission and of its last pass (which revisits every scene) and the bandwidth "
               "ratios, per setting; the tables below give every run.\n", tables["over_seeds"] + "\n",
               "## Online responsivity: AUC-OP (Table III)\n",
               "Per-frame scores of the live filter (its `score` messages, recorded on the robot's router): "
               "*memory only* is the visual "
               "memory's score (with the operator's N feedback written in), *memory + detector* is the fused "
               "score max(memory, confidence of a human-informed class). A random score is shown beside them: "
               "this metric is generous to noisy scores (docs/design.md).\n", tables["responsivity"] + "\n",
               "## Bandwidth (Table IV)\n", tables["bandwidth"] + "\n",
               "### The link's bytes by key expression\n" if tables["link_by_key"] else "",
               "Payload bytes per key, counted where they arrived (a client on each router subscribed to the "
               "expressions the far side's services already subscribe to); the rest of each direction is zenoh's "
               "own traffic. Scenes are compared by their JPEG bytes.\n" if tables["link_by_key"] else "",
               tables["link_by_key"] + "\n" if tables["link_by_key"] else "",
               "## Robot detector: novel-class AP over mission time\n", tables["detector"] + "\n",
               "## Annotation → first robot-side detection\n", tables["delays"] + "\n",
               "## Operator\n",
               "\n".join(f"- {r['name']}: {r['verdicts']['interesting']} I ({r['verdicts']['boxes']} boxes), "
                         f"{r['verdicts']['uninteresting']} N; {r['scored_fraction']:.0%} of frames scored by the "
                         f"filter; {_unscored(r['score_coverage'])}" for r in results) + "\n",
               "## Notes\n" if notes else "", "\n".join(f"- {n}" for n in notes) + ("\n" if notes else ""),
               "## Plots\n", "\n".join(f"- ![{p}]({p})" for p in plots) + "\n"]
    (out / "summary.md").write_text("\n".join(s for s in summary if s))
    return {"results": results, "tables": tables, "plots": plots}
