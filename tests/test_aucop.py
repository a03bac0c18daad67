"""AUC-OP (eval/aucop.py) and the ``airint eval aucop`` command (eval/aucop_report.py).

Hand-checked cases use L = 10 frames and resolution R = 10, so window length N_i = i and
the curve has 11 points (point 0 is always 1); AUC-OP = (number of detected points) / 11
for a single ground-truth frame.
"""
from __future__ import annotations

import argparse
import json
import warnings

import numpy as np
import pytest

from eval.aucop import (
    MissingFramesWarning,
    aucop,
    evaluate_dataset,
    load_ground_truth,
    load_scores,
    online_precision_curve,
    online_precision_curves,
)
from shared.paths import subt_dir
from cli import args as cli_args
from eval import aucop_report as eval_aucop

SUBT_SEQUENCES = [  # README order: sequence I of scores-reference/SubTF-I.txt
    "0817-ugv0-tunnel0", "0817-ugv1-tunnel0", "0818-ugv0-tunnel1", "0818-ugv1-tunnel1",
    "0820-ugv0-tunnel1", "0821-ugv0-tunnel0", "0821-ugv1-tunnel0",
]


def brute_force_curves(scores, gt, deltas, tol, min_object, resolution):
    """The definition, transcribed literally (sort every window): the oracle."""
    s = np.asarray(scores, dtype=float)
    gt = sorted(set(int(g) for g in gt))
    length = s.size
    truth = np.zeros(length, dtype=int)
    truth[gt] = 1
    out = np.ones((len(deltas), resolution + 1))
    for j, delta in enumerate(deltas):
        for i in range(1, resolution + 1):
            n = i * length // resolution
            detected = 0
            for g in gt:
                lo = max(0, g - n + 1)
                window = np.sort(s[lo:g + 1])[::-1]
                k = max(min_object, int(truth[lo:g + 1].sum() * delta))
                near = s[max(0, g - tol):min(length, g + tol + 1)]
                if k <= 0 or window.size < k or (near >= window[k - 1]).any():
                    detected += 1
            out[j, i] = detected / len(gt)
    return out


# --------------------------------------------------------------------------- hand-checked


def test_peak_at_the_interesting_frame_is_perfect():
    # G = {5}; s[5] = 1 is the window maximum for every window length -> every point 1.
    s = np.zeros(10)
    s[5] = 1.0
    curve = online_precision_curve(s, [5], resolution=10)
    assert curve.shape == (11,)
    assert np.all(curve == 1.0)
    assert aucop(s, [5]) == 1.0  # default R = 100 too


def test_peak_elsewhere_exact_value():
    # G = {5}, s[0] = 1, all else 0, tol = 1, R = 10: window = frames 6-i .. 5.
    # i = 1..5: window is all zeros, K = 1, top-1 = 0 and s[4..6] = 0 >= 0 -> detected (tie).
    # i = 6..10: frame 0 (score 1) is in the window, top-1 = 1 > 0 -> missed.
    # curve = [1, 1,1,1,1,1, 0,0,0,0,0] -> AUC-OP = 6/11.
    s = np.zeros(10)
    s[0] = 1.0
    curve = online_precision_curve(s, [5], tol=1, resolution=10)
    np.testing.assert_array_equal(curve, [1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0])
    assert aucop(s, [5], tol=1, resolution=10) == pytest.approx(6 / 11)


def test_tolerance_peak_at_next_frame():
    # G = {5}; s = 0.5 everywhere except s[5] = 0 and s[6] = 1 (one frame after g).
    # tol = 1: best score within ±1 of g is s[6] = 1 >= any window score -> all detected.
    # tol = 0: only s[5] = 0 counts; i = 1: window {5}, top-1 = 0 -> detected (tie);
    #          i >= 2: frame 4 (0.5) is in the window -> missed.  AUC-OP = 2/11.
    s = np.full(10, 0.5)
    s[5], s[6] = 0.0, 1.0
    assert aucop(s, [5], tol=1, resolution=10) == 1.0
    np.testing.assert_array_equal(online_precision_curve(s, [5], tol=0, resolution=10),
                                  [1, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0])
    assert aucop(s, [5], tol=0, resolution=10) == pytest.approx(2 / 11)


def test_min_object():
    # G = {5}, s[0] = 1.0, s[5] = 0.9, else 0; tol = 0, R = 10.
    # min_object = 1: K = 1; i >= 6 brings frame 0 (1.0 > 0.9) in -> missed; AUC = 6/11.
    # min_object = 2: K = 2; i = 1: window of 1 frame < K -> detected;
    #   i = 2..5: 2nd best = 0 <= 0.9; i >= 6: 2nd best = 0.9 <= 0.9 -> all detected; AUC = 1.
    s = np.zeros(10)
    s[0], s[5] = 1.0, 0.9
    assert aucop(s, [5], tol=0, min_object=1, resolution=10) == pytest.approx(6 / 11)
    assert aucop(s, [5], tol=0, min_object=2, resolution=10) == 1.0


def test_window_shorter_than_k_counts_as_detected():
    # G = {1}, s[0] = 1, s[1] = 0, else 0.5; tol = 0, R = 10: the window (frames 2-i .. 1)
    # never holds more than 2 frames.
    # min_object = 1: i = 1: {s1} top-1 = 0 -> hit; i >= 2: {s0, s1} top-1 = 1 > 0 -> missed.
    # min_object = 2: i = 1: 1 frame < K = 2 -> detected; i >= 2: 2nd best = 0 -> detected.
    # min_object = 3: the window is always shorter than K = 3 -> detected throughout.
    s = np.full(10, 0.5)
    s[0], s[1] = 1.0, 0.0
    np.testing.assert_array_equal(online_precision_curve(s, [1], tol=0, min_object=1, resolution=10),
                                  [1, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0])
    assert aucop(s, [1], tol=0, min_object=2, resolution=10) == 1.0
    assert aucop(s, [1], tol=0, min_object=3, resolution=10) == 1.0


def test_delta_two_interesting_frames():
    # L = 10, G = {8, 9}, s = [1, 1, 1, 0, 0, 0, 0, 0, 0.5, 0.2], tol = 0, R = 10.
    # delta = 1:
    #   g = 8 (1 truth frame in every window, K = 1): hit while the window (9-i .. 8) holds
    #     no score 1, i.e. i = 1..6.
    #   g = 9: i = 1: K = 1, top-1 = 0.2 -> hit; i >= 2: K = 2, 2nd best is 0.2 until frame 2
    #     enters at i = 8 (then 0.5 > 0.2) -> hit for i = 1..7.
    #   points i=1..6: 1, i=7: 1/2, i=8..10: 0 -> AUC = (1 + 6 + 0.5) / 11 = 7.5/11.
    # delta = 2:
    #   g = 8 (K = 2): i = 1 window too short; i = 2..6 2nd best 0; i = 7 2nd best 0.5 (tie)
    #     -> hit for i = 1..7; i = 8 2nd best 1 -> missed.
    #   g = 9: K = 2 at i = 1 (too short), K = 4 after; 4th best stays <= 0.2 up to i = 9,
    #     i = 10: {1, 1, 1, 0.5, ...} 4th = 0.5 > 0.2 -> missed.
    #   points i=1..7: 1, i=8,9: 1/2, i=10: 0 -> AUC = (1 + 7 + 1) / 11 = 9/11.
    s = np.array([1, 1, 1, 0, 0, 0, 0, 0, 0.5, 0.2])
    c1, c2 = online_precision_curves(s, [8, 9], deltas=(1, 2), tol=0, resolution=10)
    np.testing.assert_array_equal(c1, [1, 1, 1, 1, 1, 1, 1, 0.5, 0, 0, 0])
    np.testing.assert_array_equal(c2, [1, 1, 1, 1, 1, 1, 1, 1, 0.5, 0.5, 0])
    assert aucop(s, [8, 9], delta=1, tol=0, resolution=10) == pytest.approx(7.5 / 11)
    assert aucop(s, [8, 9], delta=2, tol=0, resolution=10) == pytest.approx(9 / 11)


def test_curve_point_zero_and_short_sequences():
    # L < R: N_i = floor(i L / R) is 0 for small i (empty window, detected).
    s = np.array([0.0, 1.0, 0.0])
    curve = online_precision_curve(s, [0], tol=0, resolution=10)
    assert curve[0] == 1.0 and curve.shape == (11,)
    np.testing.assert_allclose(curve, brute_force_curves(s, [0], (1.0,), 0, 1, 10)[0])


def test_duplicate_ground_truth_counted_once():
    s = np.zeros(10)
    s[0] = 1.0
    assert aucop(s, [5, 5, 5], tol=1, resolution=10) == aucop(s, [5], tol=1, resolution=10)


# --------------------------------------------------------------------------- properties


def test_perfect_scores_give_one():
    rng = np.random.default_rng(1)
    for _ in range(20):
        length = int(rng.integers(5, 300))
        gt = np.unique(rng.integers(0, length, int(rng.integers(1, length))))
        s = np.zeros(length)
        s[gt] = 1.0
        for tol in (0, 1, 3):
            assert aucop(s, gt, delta=1, tol=tol) == 1.0


def test_matches_brute_force_on_random_inputs():
    rng = np.random.default_rng(2)
    for trial in range(150):
        length = int(rng.integers(1, 40))
        resolution = int(rng.integers(1, 25))
        tol = int(rng.integers(0, 4))
        min_object = int(rng.integers(0, 4))
        # integer scores exercise ties; uniform scores the generic case
        s = rng.integers(0, 4, length).astype(float) if trial % 2 else rng.random(length)
        gt = np.unique(rng.integers(0, length, int(rng.integers(1, length + 1))))
        deltas = (0.5, 1.0, 1.5, 2.0, 4.0)
        got = online_precision_curves(s, gt, deltas, tol, min_object, resolution)
        want = brute_force_curves(s, gt, deltas, tol, min_object, resolution)
        np.testing.assert_allclose(got, want, err_msg=f"trial {trial}")


def test_non_decreasing_in_delta_random():
    rng = np.random.default_rng(3)
    for _ in range(30):
        length = int(rng.integers(20, 500))
        s = rng.random(length)
        gt = np.unique(rng.integers(0, length, int(rng.integers(1, length // 2))))
        c1, c2, c4 = online_precision_curves(s, gt, (1, 2, 4))
        assert np.all(c1 <= c2) and np.all(c2 <= c4)
        assert 0 <= c1.mean() <= c2.mean() <= c4.mean() <= 1


def test_metric_input_errors():
    s = np.zeros(10)
    with pytest.raises(ValueError, match="empty ground truth"):
        aucop(s, [])
    with pytest.raises(ValueError, match=r"outside the sequence \[0, 9\]"):
        aucop(s, [10])
    with pytest.raises(ValueError, match="outside"):
        aucop(s, [-1])
    with pytest.raises(ValueError, match="NaN"):
        aucop(np.array([0.0, np.nan]), [0])
    with pytest.raises(ValueError, match="empty"):
        aucop(np.array([]), [0])
    with pytest.raises(ValueError, match="delta"):
        aucop(s, [1], delta=0)
    with pytest.raises(ValueError, match="resolution"):
        aucop(s, [1], resolution=0)
    with pytest.raises(ValueError, match="tol"):
        aucop(s, [1], tol=-1)


# --------------------------------------------------------------------------- file parsing


def test_load_ground_truth(tmp_path):
    p = tmp_path / "gt.txt"
    p.write_text("5\n\n3\n5\n  7  \n# a comment\n")
    assert load_ground_truth(p) == [3, 5, 7]


@pytest.mark.parametrize("body, line", [("1\n2\nx\n", 3), ("1\n2.5\n", 2), ("1 2\n", 1), ("-3\n", 1)])
def test_load_ground_truth_bad_line(tmp_path, body, line):
    p = tmp_path / "gt.txt"
    p.write_text(body)
    with pytest.raises(ValueError, match=rf"gt\.txt, line {line}\b"):
        load_ground_truth(p)


def test_load_ground_truth_empty(tmp_path):
    p = tmp_path / "gt.txt"
    p.write_text("\n\n")
    with pytest.raises(ValueError, match="no ground-truth"):
        load_ground_truth(p)


def test_load_scores(tmp_path):
    p = tmp_path / "s.txt"
    p.write_text("0 0.5\n2 1.5\n\n1 -0.25\n")
    np.testing.assert_array_equal(load_scores(p), [0.5, -0.25, 1.5])


def test_load_scores_missing_frames_warn(tmp_path):
    p = tmp_path / "s.txt"
    p.write_text("0 0.5\n3 1.0\n")
    with pytest.warns(MissingFramesWarning, match="2 of 4 frames"):
        s = load_scores(p)
    assert s[0] == 0.5 and s[3] == 1.0 and np.all(np.isneginf(s[1:3]))


@pytest.mark.parametrize("body, line", [
    ("0 0.1\n1\n", 2),            # one field
    ("0 0.1\n1 abc\n", 2),        # score not a number
    ("0 0.1\n1 0.2 3\n", 2),      # three fields
    ("0 0.1\n1.5 0.2\n", 2),      # fractional frame index
    ("0 0.1\n1 0.2\n0 0.3\n", 3),  # repeated frame
    ("0 nan\n", 1),               # not finite
    ("-1 0.5\n", 1),              # negative frame
])
def test_load_scores_bad_line(tmp_path, body, line):
    p = tmp_path / "s.txt"
    p.write_text(body)
    with pytest.raises(ValueError, match=rf"s\.txt, line {line}\b"):
        load_scores(p)


def test_evaluate_dataset_structure_and_errors(tmp_path):
    gt, sc = tmp_path / "gt.txt", tmp_path / "s.txt"
    gt.write_text("5\n")
    sc.write_text("".join(f"{i} {1.0 if i == 0 else 0.0}\n" for i in range(10)))
    r = evaluate_dataset([(gt, sc), (gt, sc)], deltas=(1, 2.5), tol=1, resolution=10, sequence_curves=True)
    assert set(r) == {"parameters", "aucop", "curves", "sequences"}
    assert list(r["aucop"]) == ["1", "2.5"]
    assert r["aucop"]["1"] == pytest.approx(6 / 11)
    assert len(r["curves"]["1"]) == 11
    seq = r["sequences"][0]
    assert seq["frames"] == 10 and seq["interesting"] == 1 and seq["missing_frames"] == 0
    assert seq["ground_truth"] == str(gt) and seq["scores"] == str(sc)
    assert len(seq["curves"]["2.5"]) == 11
    json.dumps(r)  # JSON-ready

    gt.write_text("12\n")
    with pytest.raises(ValueError, match=r"gt\.txt.*outside the sequence"):
        evaluate_dataset([(gt, sc)])


# --------------------------------------------------------------------------- SubT


def _subt_pairs(annotation: int):
    root = subt_dir()
    if not root.is_dir():
        pytest.skip(f"SubT data not found at {root} (set AIRINT_SUBT to its directory)")
    return [(root / "ground-truth" / f"{name}-interest-{annotation}.txt",
             root / "scores-reference" / f"SubTF-{i}.txt") for i, name in enumerate(SUBT_SEQUENCES)]


@pytest.mark.parametrize("annotation", [1, 2])
def test_subt_reference_scores(annotation, record_property):
    pairs = _subt_pairs(annotation)
    with warnings.catch_warnings():
        warnings.simplefilter("error", MissingFramesWarning)  # the reference scores are dense
        r = evaluate_dataset(pairs, deltas=(1, 2, 4))
    assert len(r["sequences"]) == 7
    for seq in r["sequences"]:
        assert seq["frames"] > 1000 and 0 < seq["interesting"] < seq["frames"]
        values = [seq["aucop"][k] for k in ("1", "2", "4")]
        assert all(0.0 <= v <= 1.0 for v in values)
        assert values[0] <= values[1] <= values[2]
    for key in ("1", "2", "4"):
        assert r["aucop"][key] == pytest.approx(np.mean([s["aucop"][key] for s in r["sequences"]]))
    curves = [np.asarray(r["curves"][k]) for k in ("1", "2", "4")]
    assert np.all(curves[0] <= curves[1]) and np.all(curves[1] <= curves[2])
    figures = {k: round(v, 6) for k, v in r["aucop"].items()}
    record_property(f"subt_interest_{annotation}_aucop", figures)
    print(f"\nSubT interest-{annotation} AUC-OP (mean of 7, tol=1): {figures}")
    if annotation == 2:
        # Regression against the published SubT tools (github.com/wang-chen/SubT README):
        # "mean accuracy: [0.26001525 0.37333027 0.5226512]" for these very scores on
        # interest-2 (the README's command says --delta 1 2 3, but the third figure is delta 4).
        assert r["aucop"]["1"] == pytest.approx(0.26001525, abs=1e-8)
        assert r["aucop"]["2"] == pytest.approx(0.37333027, abs=1e-8)
        assert r["aucop"]["4"] == pytest.approx(0.5226512, abs=1e-7)


def test_subt_one_sequence_matches_brute_force():
    gt_path, scores_path = _subt_pairs(2)[0]
    s, gt = load_scores(scores_path), load_ground_truth(gt_path)
    deltas = (1.0, 2.0, 4.0)
    np.testing.assert_allclose(online_precision_curves(s, gt, deltas, 1, 1, 20),
                               brute_force_curves(s, gt, deltas, 1, 1, 20))


# --------------------------------------------------------------------------- CLI


def _run_cli(argv):
    parser = argparse.ArgumentParser(prog="airint eval aucop")
    cli_args.eval_aucop(parser)
    return eval_aucop.run(parser.parse_args(argv))


@pytest.fixture
def small_files(tmp_path):
    gt, sc = tmp_path / "gt.txt", tmp_path / "s.txt"
    gt.write_text("5\n")
    sc.write_text("".join(f"{i} {1.0 if i == 0 else 0.0}\n" for i in range(10)))
    return str(gt), str(sc)


def test_cli_table(small_files, capsys):
    gt, sc = small_files
    assert _run_cli(["--ground-truth", gt, gt, "--scores", sc, sc, "--resolution", "10"]) == 0
    out = capsys.readouterr().out
    assert "delta=1" in out and "delta=2" in out and "delta=4" in out
    assert "mean (2 sequences)" in out and f"{6 / 11:.4f}" in out


def test_cli_json(small_files, capsys):
    gt, sc = small_files
    assert _run_cli(["--ground-truth", gt, "--scores", sc, "--resolution", "10", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert {"aucop", "sequences"} <= set(data)
    assert set(data["aucop"]) == {"1", "2", "4"}
    assert data["aucop"]["1"] == pytest.approx(6 / 11)
    assert data["sequences"][0]["ground_truth"] == gt and data["sequences"][0]["scores"] == sc
    assert set(data["sequences"][0]["aucop"]) == {"1", "2", "4"}


def test_cli_count_mismatch(small_files, capsys):
    gt, sc = small_files
    assert _run_cli(["--ground-truth", gt, gt, "--scores", sc]) == 2
    err = capsys.readouterr().err
    assert err.startswith("airint eval aucop: error:") and "2 --ground-truth" in err


def test_cli_missing_file(small_files, tmp_path, capsys):
    gt, _ = small_files
    missing = str(tmp_path / "nope.txt")
    assert _run_cli(["--ground-truth", gt, "--scores", missing]) == 2
    err = capsys.readouterr().err
    assert err.strip().count("\n") == 0  # one line, no traceback
    assert err.startswith("airint eval aucop: error:") and "nope.txt" in err


def test_cli_bad_line(small_files, tmp_path, capsys):
    _, sc = small_files
    bad = tmp_path / "bad.txt"
    bad.write_text("1\noops\n")
    assert _run_cli(["--ground-truth", str(bad), "--scores", sc]) == 2
    err = capsys.readouterr().err
    assert "airint eval aucop: error:" in err and "line 2" in err


def test_cli_missing_frames_warning(small_files, tmp_path, capsys):
    gt, _ = small_files
    sparse = tmp_path / "sparse.txt"
    sparse.write_text("0 1.0\n9 0.0\n5 0.5\n")
    assert _run_cli(["--ground-truth", gt, "--scores", str(sparse)]) == 0
    assert "airint eval aucop: warning:" in capsys.readouterr().err


def test_cli_bad_flag_value(small_files):
    gt, sc = small_files
    with pytest.raises(SystemExit) as exc:
        _run_cli(["--ground-truth", gt, "--scores", sc, "--delta", "0"])
    assert exc.value.code == 2


def test_cli_help_strings():
    parser = argparse.ArgumentParser(prog="airint eval aucop")
    cli_args.eval_aucop(parser)
    for action in parser._actions:
        assert action.help, action.dest


def test_cli_plot(small_files, tmp_path, capsys):
    gt, sc = small_files
    png = tmp_path / "curves.png"
    assert _run_cli(["--ground-truth", gt, "--scores", sc, "--plot", str(png)]) == 0
    data = png.read_bytes()
    assert len(data) > 1000 and data[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_plot_bad_directory(small_files, tmp_path, capsys):
    gt, sc = small_files
    assert _run_cli(["--ground-truth", gt, "--scores", sc, "--plot", str(tmp_path / "no" / "x.png")]) == 2
    assert "airint eval aucop: error:" in capsys.readouterr().err


def test_format_table_reusable(small_files):
    gt, sc = small_files
    text = eval_aucop.format_table(evaluate_dataset([(gt, sc)], resolution=10))
    assert "gt" in text and "s" in text and "mean (1 sequence)" in text
