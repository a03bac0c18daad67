"""``airint eval mission``: the report maths on synthetic data, the simulated operator's rules, and
one end-to-end ``--quick`` run of the real processes (slow)."""
from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import threading

import numpy as np
import pytest

from eval.mission.operator import FewShotBudget, OperatorSim, verdict_body
from eval.aucop import online_precision_curves
from eval.mission.report import (analyse_run, bandwidth, dense_scores, detection_delays, markdown_tables,
                                   summary_over_seeds, messages,
                                   mission_ground_truth, responsivity, score_coverage, write_report)
from shared.wire.protocol import Detections, FrameScore
from tests.procs import REPO


def scores(rows):
    """FrameScore messages from ``(frame seq, memory, fused, count)`` rows."""
    return [FrameScore("r", seq, 100.0 + seq, m, f, n) for seq, m, f, n in rows]


def detection(stamp, seq, head_version, boxes=(), informed=("starfish",)):
    """A Detections message of ``(x1, y1, x2, y2, label)`` boxes."""
    return Detections("r", seq, stamp, [{"box": list(map(float, b[:4])), "label": b[4], "score": 0.9} for b in boxes],
                      head_version, "m", 320, 320, 0.1, list(informed))


# ---------------------------------------------------------------------------------------------
# Scores and ground truth
# ---------------------------------------------------------------------------------------------
def test_dense_scores_carry_the_last_score_over_skipped_frames():
    rows = scores([(1, 0.4, 0.9, 1), (4, 0.2, 0.3, 2), (9, 1.0, 1.0, 3)])
    memory, fused, scored = dense_scores(rows, 6)
    assert memory.tolist() == [0.0, 0.4, 0.4, 0.4, 0.2, 0.2]
    assert fused.tolist() == [0.0, 0.9, 0.9, 0.9, 0.3, 0.3]
    assert scored.tolist() == [False, True, False, False, True, False]
    # record.json holds the messages' fields as maps: the same scores
    as_json = json.loads(json.dumps([dataclasses.asdict(r) for r in rows]))
    assert messages(FrameScore, as_json) == rows
    assert [a.tolist() for a in dense_scores(as_json, 6)] == [memory.tolist(), fused.tolist(), scored.tolist()]


def test_frames_without_a_score_are_counted_skipped_or_lost():
    # counts 1..8 scored frames 0, 1, 3, 4, 5, 7, 8, 9 of a 10-frame mission; the messages of counts
    # 3 (frame 3) and 6 (frame 7) were lost, frames 2 and 6 skipped; the filter's counter says 10
    # (counts 9, 10: frames after the mission's end)
    rows = scores([(0, .1, .1, 1), (1, .2, .2, 2), (4, .4, .4, 4), (5, .5, .5, 5), (8, .8, .8, 7), (9, .9, .9, 8)])
    assert score_coverage(rows, 10, frames_scored=10) == {"scored": 6, "skipped": 2, "lost": 2}
    assert score_coverage(rows, 10) == {"scored": 6, "skipped": 2, "lost": 2}
    # frame 9's message lost too: only the filter's counter tells, and only one frame is left after 8
    assert score_coverage(rows[:-1], 10, frames_scored=10) == {"scored": 5, "skipped": 2, "lost": 3}
    assert score_coverage(rows[:-1], 10) == {"scored": 5, "skipped": 3, "lost": 2}
    assert score_coverage([], 5, frames_scored=2) == {"scored": 0, "skipped": 3, "lost": 2}
    # the report says it
    run = {"name": "r", "frames": 10, "pass_len": 10, "ground_truth": [4], "scores": rows,
           "counters": {"frames_scored": 10.0}}
    assert analyse_run(run, random_draws=2)["score_coverage"] == {"scored": 6, "skipped": 2, "lost": 2}


def test_mission_ground_truth_repeats_per_pass_and_stops_at_the_end():
    assert mission_ground_truth([2, 5], 10, 25) == [2, 5, 12, 15, 22]
    with pytest.raises(ValueError):
        mission_ground_truth([1], 0, 5)


# ---------------------------------------------------------------------------------------------
# AUC-OP comparison
# ---------------------------------------------------------------------------------------------
def _synthetic_mission(n=400, seed=0):
    rng = np.random.default_rng(seed)
    gt = sorted(rng.choice(n, 25, replace=False).tolist())
    truth = np.zeros(n)
    truth[gt] = 1.0
    memory = 0.5 * truth + rng.random(n)     # informative but noisy
    fused = np.maximum(memory, 0.9 * truth)  # a detector that fires on the interesting frames
    return gt, memory, fused


def test_responsivity_matches_aucop_and_ranks_fused_over_memory_over_random():
    gt, memory, fused = _synthetic_mission()
    t = responsivity(gt, {"memory": memory, "fused": fused}, random_draws=10)
    for name, s in (("memory", memory), ("fused", fused)):
        expect = online_precision_curves(s, gt).mean(axis=1)
        assert [t["aucop"][name][k] for k in ("1", "2", "4")] == pytest.approx(expect.tolist())
        assert len(t["curves"][name]["1"]) == 101
    for k in ("1", "2", "4"):
        assert t["aucop"]["fused"][k] >= t["aucop"]["memory"][k] >= t["random"]["mean"][k] - 0.05
        assert 0 <= t["random"]["mean"][k] <= 1 and t["random"]["std"][k] >= 0
    assert t["aucop"]["fused"]["1"] > t["random"]["mean"]["1"] + 0.2
    assert t["frames"] == 400 and t["interesting"] == 25
    assert responsivity([], {"memory": memory}) is None


def test_random_baseline_is_deterministic_by_seed():
    gt, memory, _ = _synthetic_mission()
    a = responsivity(gt, {"memory": memory}, random_draws=5, seed=3)["random"]
    b = responsivity(gt, {"memory": memory}, random_draws=5, seed=3)["random"]
    assert a == b


# ---------------------------------------------------------------------------------------------
# Bandwidth and the detector's delays
# ---------------------------------------------------------------------------------------------
def test_bandwidth_ratios():
    b = bandwidth(1000, 20_000_000, {"sent": 110, "resent": 10, "selected": 100, "frames_scored": 990}, 100,
                  2_100_000, {"bytes_delivered": 2_500_000, "bytes_dropped": 0})
    assert b["scene_ratio"] == pytest.approx(0.1)
    assert b["byte_ratio"] == pytest.approx(0.105)
    assert b["link_byte_ratio"] == pytest.approx(0.125)
    assert b["sent"] == 110 and b["frames_scored"] == 990
    assert "link_bytes" not in bandwidth(10, 100, {}, 1, 10)


def test_link_bytes_are_split_by_key_and_the_rest_of_each_direction_is_zenoh_s_own():
    keys = {"scene": {"direction": "up", "key": "airint/r/scene/**", "messages": 10, "bytes": 1_000_000},
            "status": {"direction": "up", "key": "airint/r/status", "messages": 100, "bytes": 50_000},
            "head": {"direction": "down", "key": "airint/model/head", "messages": 2, "bytes": 30_000}}
    link = {"bytes_delivered": 1_400_000, "bytes_up": 1_100_000, "bytes_down": 300_000}
    b = bandwidth(1000, 20_000_000, {}, 10, 990_000, link, keys, {"head_reply_bytes": 15_000})
    rows = {(r["direction"], r["name"]): r["bytes"] for r in b["link_by_key"]}
    assert rows[("up", "framing, declarations, keep-alive, ping")] == 50_000
    assert rows[("down", "head (query replies)")] == 15_000
    assert rows[("down", "framing, declarations, keep-alive, ping")] == 255_000
    assert sum(rows.values()) == link["bytes_delivered"]
    assert b["link_to_scene_bytes"] == pytest.approx(1_400_000 / 990_000)
    text = markdown_tables([{"name": "run", "params": {}, "responsivity": {}, "bandwidth": b, "ap": [], "delays": []}])
    assert "1.41 × the scenes' JPEG bytes (budget ≤ 1.3: **not met**)" in text["link_by_key"]
    assert "| run | up | scene | `airint/r/scene/**` | 10 | 1000.0 | 71.4% |" in text["link_by_key"]


def test_detection_delay_is_the_first_informed_detection_after_the_verdict():
    decisions = [
        {"verdict": "uninteresting", "boxes": [], "decided": 5.0, "scene_id": 1, "frame_seq": 3},
        {"verdict": "interesting", "boxes": [{"box": [0, 0, 5, 5], "label": "starfish"},
                                             {"box": [1, 1, 6, 6], "label": "penguin"}],
         "decided": 10.0, "scene_id": 2, "frame_seq": 7},
        {"verdict": "interesting", "boxes": [{"box": [0, 0, 5, 5], "label": "puffin"}], "decided": 20.0,
         "scene_id": 3, "frame_seq": 9},
    ]
    box = (0, 0, 30, 30, "starfish")
    detections = [detection(9.0, 50, 0, [box]), detection(12.5, 60, 1, [box], informed=[]),
                  detection(13.0, 61, 1, [box]), detection(14.0, 62, 2, [box])]
    rows = detection_delays(decisions, detections, ["starfish", "puffin"])
    assert [(r["class"], r["delay_s"], r["detected_frame"], r["head_version"]) for r in rows] == [
        ("starfish", 3.0, 61, 1), ("puffin", None, None, None)]
    assert not rows[0]["judged"] and rows[0]["on_object_delay_s"] is None  # no ground truth: not judged


def test_a_detection_on_the_object_is_told_from_one_elsewhere():
    decisions = [{"verdict": "interesting", "boxes": [{"box": [0, 0, 5, 5], "label": "starfish"}],
                  "decided": 10.0, "scene_id": 2, "frame_seq": 7}]
    truth = {"61": [[100, 100, 140, 150, "starfish"]], "62": [[100, 100, 140, 150, "starfish"]],
             "63": [[10, 10, 40, 40, "penguin"]]}
    detections = [detection(11.0, 60, 1, [(0, 0, 30, 30, "starfish")]),         # no starfish on frame 60
                  detection(12.0, 61, 1, [(0, 0, 30, 30, "starfish")]),         # a starfish, elsewhere
                  detection(13.0, 62, 1, [(102, 98, 141, 150, "starfish")]),    # on it
                  detection(14.0, 63, 1, [(10, 10, 40, 40, "starfish")])]       # on a penguin
    (row,) = detection_delays(decisions, detections, ["starfish"], truth)
    assert (row["delay_s"], row["detected_frame"]) == (1.0, 60)
    assert row["judged"] and (row["on_object_delay_s"], row["on_object_frame"]) == (3.0, 62)
    assert (row["on_object_after"], row["detections_after"]) == (1, 4)
    (none,) = detection_delays(decisions, detections[:2], ["starfish"], truth)
    assert none["on_object_delay_s"] is None and none["on_object_after"] == 0


# ---------------------------------------------------------------------------------------------
# The simulated operator's rules
# ---------------------------------------------------------------------------------------------
def test_operator_gives_at_most_k_boxes_per_class_and_clips_them():
    budget = FewShotBudget(2)
    truth = {1: [((0, 0, 10, 10), "starfish"), ((5, 5, 400, 30), "starfish"), ((3, 3, 3.5, 9), "penguin")],
             2: [((10, 10, 20, 20), "starfish"), ((1, 1, 9, 9), "penguin")], 3: []}
    scene = lambda sid, f: {"id": sid, "frame_seq": f, "width": 320, "height": 320}  # noqa: E731
    body, classes = verdict_body(scene(1, 1), truth.get, budget)
    assert body["verdict"] == "interesting" and classes == ["penguin", "starfish"]
    assert body["boxes"] == [{"box": [0, 0, 10, 10], "label": "starfish"},
                             {"box": [5, 5, 320, 30], "label": "starfish"}]  # clipped; the 0.5 px box left out
    body, _ = verdict_body(scene(2, 2), truth.get, budget)
    assert body["boxes"] == [{"box": [1, 1, 9, 9], "label": "penguin"}]  # starfish budget spent
    body, _ = verdict_body(scene(3, 3), truth.get, budget)
    assert body == {"verdict": "uninteresting", "id": "sim-3"}


class _FakeUi:
    def __init__(self, scenes):
        self.scenes, self.verdicts = list(scenes), []

    def next_pending(self):
        return len(self.scenes), (self.scenes[0] if self.scenes else None)

    def verdict(self, scene_id, body):
        self.verdicts.append((scene_id, body))
        self.scenes = [s for s in self.scenes if s["id"] != scene_id]
        return 200, {}


def test_operator_loop_judges_the_head_of_the_queue_after_its_delay():
    scenes = [{"id": i, "robot": "r", "seq": i, "frame_seq": f, "score": 0.5, "source": "memory", "width": 64,
               "height": 64} for i, f in ((1, 4), (2, 8))]
    ui = _FakeUi(scenes)
    op = OperatorSim(ui, lambda f: [((1, 1, 9, 9), "starfish")] if f == 8 else [], k=1, delay_s=0.0)
    stop = threading.Event()
    assert op.step(stop) and op.step(stop) and not op.step(stop)
    assert [v[1]["verdict"] for v in ui.verdicts] == ["uninteresting", "interesting"]
    assert op.idle() and [d["frame_seq"] for d in op.records()] == [4, 8]


# ---------------------------------------------------------------------------------------------
# The report of a synthetic run
# ---------------------------------------------------------------------------------------------
def test_report_of_a_synthetic_run_writes_tables_plots_and_summary(tmp_path):
    gt, memory, fused = _synthetic_mission(n=200)
    run = {"name": "clean-k1-s0", "params": {"seed": 0, "k": 1}, "frames": 200, "pass_len": 100,
           "ground_truth": gt,
           # every 7th frame skipped; the message of the 51st scored frame lost
           "scores": scores((i, memory[i], fused[i], n + 1 + (n >= 50))
                            for n, i in enumerate(i for i in range(200) if i % 7)),
           "counters": {"frames_scored": 172, "selected": 20, "sent": 21, "resent": 1}, "frame_bytes": 4_000_000,
           "scenes_stored": 20, "scene_bytes": 400_000, "link": {"bytes_delivered": 600_000},
           "decisions": [{"scene_id": 1, "frame_seq": gt[0], "verdict": "interesting", "decided": 3.0,
                          "boxes": [{"box": [0, 0, 4, 4], "label": "starfish"}], "truth_classes": ["starfish"]}],
           "detections": [detection(5.5, gt[0] + 3, 1, [(0, 0, 4, 4, "starfish")])], "novel_classes": ["starfish"],
           "ap": [{"t": 0.0, "version": 0, "AP": 0.0, "AP50": 0.0, "per_class": {"starfish": {"AP": 0.0, "AP50": 0.0}}},
                  {"t": 4.0, "version": 1, "AP": 12.0, "AP50": 30.0, "per_class": {"starfish": {"AP": 12.0, "AP50": 30.0}}}],
           "notes": []}
    res = analyse_run(run, random_draws=5)
    assert set(res["responsivity"]) == {"whole", "pass 1", "pass 2"}
    assert res["scored_fraction"] == pytest.approx(sum(1 for i in range(200) if i % 7) / 200)
    assert res["delays"][0]["delay_s"] == pytest.approx(2.5)
    assert res["verdicts"] == {"interesting": 1, "uninteresting": 0, "boxes": 1, "correct": 1}
    assert res["score_coverage"] == {"scored": 171, "skipped": 28, "lost": 1}
    tables = markdown_tables([res])
    assert "memory + detector" in tables["responsivity"] and "random" in tables["responsivity"]
    assert "| 0.100 |" in tables["bandwidth"]
    out = write_report(tmp_path, [run])
    for name in ("summary.md", "tables.json", "responsivity.md", "bandwidth.md", "detector.md", "delays.md",
                 "aucop_clean-k1-s0.png", "scores_clean-k1-s0.png", "ap_over_time.png"):
        assert (tmp_path / name).stat().st_size > 0, name
    assert (tmp_path / "aucop_clean-k1-s0.png").read_bytes()[:4] == b"\x89PNG"
    assert ("86% of frames scored by the filter; frames without a score: 28 skipped by the filter under load, "
            "1 whose score message was lost (both take") in (tmp_path / "summary.md").read_text()
    saved = json.loads((tmp_path / "tables.json").read_text())
    assert saved[0]["responsivity"]["whole"]["aucop"]["fused"]["1"] == pytest.approx(
        out["results"][0]["responsivity"]["whole"]["aucop"]["fused"]["1"])


# ---------------------------------------------------------------------------------------------
# End to end: the real processes, a short mission
# ---------------------------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.zenoh
def test_quick_mission_end_to_end(tmp_path):
    out = tmp_path / "mission"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-m", "cli", "eval", "mission", "--quick", "--k", "1",
                           "--max-images", "15", "--eval-images", "12", "--out", str(out)],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=420)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    for name in ("summary.md", "tables.json", "responsivity.md", "bandwidth.md", "aucop_clean-k1-s0.png",
                 "scores_clean-k1-s0.png"):
        assert (out / name).stat().st_size > 0, name
    res = json.loads((out / "tables.json").read_text())[0]
    whole = res["responsivity"]["whole"]
    assert whole is not None and whole["frames"] > 100 and whole["interesting"] > 0
    for name in ("memory", "fused"):
        assert all(0.0 <= v <= 1.0 for v in whole["aucop"][name].values())
    bw = res["bandwidth"]
    assert bw["frames"] == whole["frames"] and 0 < bw["scenes_stored"] < bw["frames"]
    assert 0 < bw["byte_ratio"] < 1 and bw["link_bytes"] > bw["scene_bytes"] * 0.5
    # the link's bytes by key: every byte accounted for, the scenes the most of them
    by_key = {(r["direction"], r["name"]): r for r in bw["link_by_key"]}
    assert sum(r["bytes"] for r in by_key.values()) == bw["link_bytes"]
    assert by_key[("up", "scene")]["bytes"] >= bw["scene_bytes"] and by_key[("up", "status")]["messages"] > 10
    assert max(by_key.values(), key=lambda r: r["bytes"])["name"] == "scene"
    assert (out / "link_by_key.md").read_text().count("| clean-k1-s0 |") == len(by_key) + 1
    assert res["verdicts"]["interesting"] + res["verdicts"]["uninteresting"] > 0
    assert res["scored_fraction"] > 0.5
    if res["params"]["detector"]:
        assert res["ap"] and all(np.isfinite(a["AP50"]) for a in res["ap"])


def test_condensed_ap_keeps_first_last_new_classes_and_changes():
    from eval.mission.report import condensed_ap
    rows = [{"t": 0, "AP50": 0.0, "classes": []}, {"t": 1, "AP50": 10.0, "classes": ["a"]},
            {"t": 2, "AP50": 10.2, "classes": ["a"]}, {"t": 3, "AP50": 12.0, "classes": ["a"]},
            {"t": 4, "AP50": 12.1, "classes": ["a"]}, {"t": 5, "AP50": 12.1, "classes": ["a"]}]
    assert [r["t"] for r in condensed_ap(rows)] == [0, 1, 3, 5]


def test_summary_over_seeds_groups_runs_that_differ_only_in_the_seed():
    def result(link, seed, mem, bw):
        resp = {"aucop": {"memory": {"1": mem, "2": mem, "4": mem}, "fused": {"1": mem + 0.1, "2": mem, "4": mem}},
                "random": {"mean": {"1": 0.3, "2": 0.5, "4": 0.75}}}
        return {"params": {"link": link, "k": 1, "ratio": 3.0, "seed": seed},
                "responsivity": {"whole": resp, "pass 1": resp, "pass 2": resp},
                "bandwidth": {"scene_ratio": bw, "byte_ratio": bw, "link_byte_ratio": 2 * bw}}

    text = summary_over_seeds([result("clean", 0, 0.2, 0.1), result("clean", 1, 0.4, 0.3), result("lossy", 0, 0.5, 0.2)])
    rows = text.splitlines()[2:]
    assert len(rows) == 4  # clean whole + last pass, lossy whole + last pass
    assert rows[0].startswith("| clean | 1 | 3.0 | 2 | whole | 0.300 ± 0.100 / ")
    assert "| 0.400 ± 0.100 / 0.300 ± 0.100" in rows[0] and rows[0].endswith("| 0.200 ± 0.100 | 0.200 ± 0.100 | 0.400 ± 0.200 |")
    assert rows[1].split(" | ")[4] == "pass 2" and rows[2].startswith("| lossy | 1 | 3.0 | 1 | whole | 0.500 / ")
