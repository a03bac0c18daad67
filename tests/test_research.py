"""The research probes (research/) run for real on a few aquarium photos and print sound tables."""
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import json
import re

import pytest

from shared.paths import aquarium_dir, base_checkpoint
from shared.vision.weights import weights_path


@pytest.fixture(scope="module", autouse=True)
def needs_data():
    if not weights_path().exists() or not (aquarium_dir() / "train").is_dir() or not base_checkpoint().exists():
        pytest.skip("needs the ImageNet weights (make setup), the base checkpoint and the aquarium data set")


def table(out: str) -> list[dict[str, str]]:
    """The rows of the one markdown table in ``out``, keyed by its header."""
    lines = [ln for ln in out.splitlines() if ln.startswith("|")]
    cells = [[c.strip() for c in ln.strip().strip("|").split("|")] for ln in lines]
    assert len(cells) >= 2 and set("".join(cells[1])) <= set("-:"), out
    return [dict(zip(cells[0], row, strict=True)) for row in cells[2:]]


def percent(cell: str) -> float:
    m = re.fullmatch(r"(\d+) ?%", cell)
    assert m, cell
    v = int(m.group(1)) / 100
    assert 0 <= v <= 1, cell
    return v


def probe_args(*argv) -> list[str]:
    return [str(a) for a in argv]


@pytest.mark.slow
def test_proposals_covers_every_instance_once_and_more_proposals_cover_more_and_cost_more(capsys):
    from research import probe_proposals
    from shared.detection.data import load_split

    novel = ["puffin", "starfish"]
    assert probe_proposals.main(probe_args("--novel", ",".join(novel), "--max-images", 3, "--timing-images", 2,
                                           "--proposals", 50, 150, 1000)) == 0
    out = capsys.readouterr().out
    assert out.startswith("3 valid+test photos with puffin, starfish; inference timed on 2 of them, 1 thread")
    rows = table(out)
    assert list(rows[0]) == ["proposals", "puffin instances covered", "starfish instances covered", "ms/photo",
                             "vs the first row"]
    assert [r["proposals"] for r in rows] == ["50", "150", "1000"]

    photos, _ = load_split(str(aquarium_dir()), ["valid", "test"], keep=novel)
    photos = [im for im in photos if len(im.boxes)][:3]
    instances = {c: sum(lab == c for im in photos for lab in im.labels) for c in novel}
    assert all(instances.values())  # both classes are in the first three photos
    covered = {c: [] for c in novel}
    for r in rows:
        for c in novel:
            m = re.fullmatch(r"(\d+)% of (\d+)", r[f"{c} instances covered"])
            assert m and int(m.group(2)) == instances[c], r
            share = int(m.group(1)) / 100
            assert 0 <= share <= 1 and any(abs(share - k / instances[c]) < 0.006 for k in range(instances[c] + 1))
            covered[c].append(share)
    # more proposals are a superset of fewer (top-k before the same greedy NMS), so they never cover less
    assert all(cv == sorted(cv) for cv in covered.values()), covered
    ms = [float(r["ms/photo"]) for r in rows]
    assert rows[0]["vs the first row"] == "1.00x" and all(m > 0 for m in ms)
    assert ms[2] > ms[0]  # 20x the proposals: RoIAlign and the box head's first layer cost (~5x here)


@pytest.mark.slow
def test_representation_finds_a_class_the_box_head_knows_and_reports_every_kind(tmp_path, capsys):
    from research import probe_representation

    # penguin, a base class, is the control: its box-head imprint must find it; puffin is novel
    out_json = tmp_path / "rep.json"
    argv = probe_args("--novel", "penguin,puffin", "--max-eval-images", 8, "--seeds", 1, "--shots", 1,
                      "--json", out_json)
    assert probe_representation.main(argv) == 0
    rows = table(capsys.readouterr().out)
    assert [(r["shots"], r["representation"]) for r in rows] == [("1", k) for k in probe_representation.KINDS]
    saved = json.loads(out_json.read_text())
    assert saved["command"] == "python -m research.probe_representation " + " ".join(argv)
    assert saved["eval_images"] == 8 and len(saved["runs"]) == len(probe_representation.KINDS)
    runs = {r["kind"]: r for r in saved["runs"]}
    for r in rows:
        run = runs[r["representation"]]
        assert r["novel AP50 (proposal boxes)"] == f"{run['AP50']:.2f} ± 0.00"  # one seed: no spread
        assert 0 <= run["AP50"] <= 100
        for c in ("penguin", "puffin"):
            img = run["images"][c]
            # the first 8 valid+test photos: puffin in photos 4 and 5, penguin in 6 to 8
            assert img["photos"] == {"penguin": 3, "puffin": 2}[c]
            assert 0 <= img["hit"] <= img["ceiling"] <= 1  # a hit needs a proposal on an instance
            cell = r[f"{c}: photos hit at 5% false alarms (ceiling)"]
            hit, ceiling = re.fullmatch(r"(\d+ %) \((\d+ %)\)", cell).groups()
            assert (percent(hit), percent(ceiling)) == pytest.approx((img["hit"], img["ceiling"]), abs=0.006)
    assert runs["box_head"]["per_class_AP50"]["penguin"] > 0 and runs["box_head"]["images"]["penguin"]["hit"] > 0


@pytest.mark.slow
def test_same_object_boxes_the_annotated_stingray_again_and_lower_thresholds_box_more(capsys, tmp_path):
    import numpy as np
    import torch

    from research import probe_same_object
    from shared.detection.calibrate import threshold_at

    # the default replay's first 50 photos hold two moves over stingrays (photos 31 and 45): the
    # first is annotated, the second is the "other move of the class"
    assert probe_same_object.main(probe_args("--novel", "stingray", "--max-photos", 50, "--max-moves", 1,
                                             "--iterations", 3, "--thresholds", 0.5, 0.1,
                                             "--false-alarm-every", 50, "--calibration-images", 12,
                                             "--false-alarm-rates", 0.5, "--scores", tmp_path / "s.json")) == 0
    captured = capsys.readouterr()
    m = re.match(r"1 camera moves over photos of stingray; false alarms on (\d+) frames without them; "
                 r"3 iterations, r = 1, base pool 8 images \(3-shot\), 12 calibration photos\n", captured.out)
    assert m and int(m.group(1)) > 5, captured.out
    assert re.search(r"probe: move 31 \(stingray\): \d+ of 10 later frames hit at 0.5, "
                     r"other moves of the class hit \d of 1", captured.err), captured.err
    rows = table(captured.out)
    assert [(r["threshold"].split(" (mean")[0], r["class"], r["moves"]) for r in rows] == [
        ("0.5", "stingray", "1"), ("0.5", "all", "1"), ("0.1", "stingray", "1"), ("0.1", "all", "1"),
        ("calibrated at 50.0%", "stingray", "1"), ("calibrated at 50.0%", "all", "1")]
    cols = ["later frames hit", "moves with a hit", "other moves of the class hit", "false alarms"]
    at = {r["threshold"]: [percent(r[c]) for c in cols] for r in rows if r["class"] == "all"}
    assert at["0.5"] == [percent(r[c]) for r in rows if r["class"] == "stingray" and r["threshold"] == "0.5"
                         for c in cols]  # one class: "all" is that class
    assert all(lo >= hi for lo, hi in zip(at["0.1"], at["0.5"]))  # a lower threshold boxes no less
    later_hit, move_hit = at["0.1"][:2]
    assert later_hit > 0 and move_hit == 1.0  # the annotated stingray is boxed again in its own move
    # the scores file holds what the table was made of: the calibrated row is the head's threshold at 50 %
    moves = json.loads((tmp_path / "s.json").read_text())["moves"]
    assert len(moves) == 1 and len(moves[0]["calibration"]) == 12 and len(moves[0]["later"]) == 10
    t = threshold_at(torch.tensor(moves[0]["calibration"]), 0.5, 0.1)
    calibrated = next(r for r in rows if r["threshold"].startswith("calibrated") and r["class"] == "all")
    assert percent(calibrated["later frames hit"]) == round(np.mean(np.array(moves[0]["later"]) >= t), 2)


def test_crop_embedder_cuts_the_box_with_its_context_clamped_to_the_photo():
    import cv2
    import numpy as np
    import torch

    from research.probe_crop_reembed import MEAN, STD, CropEmbedder

    rng = np.random.default_rng(0)
    bgr = rng.integers(0, 256, (60, 80, 3), dtype=np.uint8)
    emb = CropEmbedder(torch.nn.Identity(), size=32, context=0.1)
    # 20x10 box: 10 % context is 2 px left/right and 1 px up/down; the second box leaves the photo
    # (30x20: 3 and 2 px, cut at its right and bottom edges)
    crops = emb.crops_of(bgr, np.array([[30, 20, 50, 30], [70, 50, 100, 70]], np.float32))
    rgb = bgr[:, :, ::-1]
    want0 = cv2.resize(np.ascontiguousarray(rgb[19:31, 28:52]), (32, 32), interpolation=cv2.INTER_LINEAR)
    want1 = cv2.resize(np.ascontiguousarray(rgb[48:60, 67:80]), (32, 32), interpolation=cv2.INTER_LINEAR)
    for got, want in zip(crops, (want0, want1)):
        assert np.allclose(got, (want / 255.0 - MEAN) / STD, atol=1e-5)
    # the embedding is the average over the map, in crop order, batched or not
    e = emb(bgr, np.array([[30, 20, 50, 30], [0, 0, 80, 60]], np.float32))
    assert e.shape == (2, 3) and emb.crops == 2
    assert torch.allclose(e[0], torch.from_numpy(crops[0]).permute(2, 0, 1).mean((1, 2)), atol=1e-5)


@pytest.mark.slow
def test_crop_reembed_reports_every_kind_and_a_full_cascade_equals_all_proposals(tmp_path, capsys):
    from research import probe_crop_reembed

    out_json = tmp_path / "crop.json"
    # penguin, a base class, is the control (the last layer knows it); puffin is novel. A cascade as
    # long as the proposal list re-scores every proposal: the same AP as scoring them all.
    argv = probe_args("--novel", "penguin,puffin", "--max-eval-images", 6, "--seeds", 1, "--shots", 1,
                      "--top", 20, "--cascade", 10000, "--crop-size", 64, "--json", out_json)
    assert probe_crop_reembed.main(argv) == 0
    rows = table(capsys.readouterr().out)
    kinds = ["last_layer", "crop", "last_layer+crop"]
    assert [(r["representation"], r["proposals"]) for r in rows] == (
        [(k, p) for k in kinds for p in ("all", "the RPN's best 20")]
        + [(k, "the last layer's best 10000") for k in kinds[1:]])
    saved = json.loads(out_json.read_text())
    assert saved["command"] == "python -m research.probe_crop_reembed " + " ".join(argv)
    assert saved["eval_images"] == 6 and saved["ms_per_crop"] > 0
    runs = {(r["kind"], r["top"], r["cascade"]): r for r in saved["runs"]}
    for k in kinds[1:]:
        assert runs[(k, 0, True)]["AP50"] == pytest.approx(runs[(k, 0, False)]["AP50"], abs=1e-6)
    for r in saved["runs"]:
        assert 0 <= r["AP50"] <= 100
        for c in ("penguin", "puffin"):
            assert 0 <= r["images"][c]["hit"] <= r["images"][c]["ceiling"] <= 1
    assert runs[("last_layer", 0, False)]["per_class_AP50"]["penguin"] > 0


@pytest.mark.slow
def test_bench_annotation_replays_the_bench_shots_and_its_hits_agree_with_the_threshold(capsys):
    from benchmarks import detector
    from benchmarks.detector import _images
    from research import probe_bench_annotation

    # the probe replays the bench's own photos
    assert (probe_bench_annotation.SHOT_PHOTOS, probe_bench_annotation.HELD_OUT_PHOTOS) == (
        detector.SHOT_PHOTOS, detector.HELD_OUT_PHOTOS)

    assert probe_bench_annotation.main(probe_args("--calibration-images", 12, "--iterations", 0, 3,
                                                  "--shots", 0, 1)) == 0
    out = capsys.readouterr().out
    assert re.match(r"stingray: 6 held-out photos \(make bench's\); base pool 8 images, 12 calibration photos "
                    r"cached in \d+ s; 1 thread\(s\)\n", out), out
    rows = table(out)
    shots, _ = _images("stingray")
    want = []
    for s in (0, 1):
        x1, y1, x2, y2 = shots[s].boxes[0].tolist()
        box = f"{round(x2 - x1)}x{round(y2 - y1)} at ({round(x1)}, {round(y1)}) of {shots[s].width}x{shots[s].height}"
        want += [(f"({s})", box, steps) for steps in ("0", "3")]
    assert [(r["shot photo"][-3:], r["its box (px)"], r["steps"]) for r in rows] == want
    for r in rows:
        thresh, on_best = float(r["threshold"]), float(r["best on an instance"])
        hit, held = (int(v) for v in r["held-out photos hit"].split(" / "))
        assert 0.1 <= thresh <= 1.0 and held == 6 and 0 <= hit <= held
        # a held-out photo is hit exactly when a box on an instance reaches the threshold (2 decimals shown)
        assert (hit > 0) == (on_best >= thresh) or abs(on_best - thresh) <= 0.01, r
        assert re.fullmatch(r"[a-z]+@0\.\d\d|[a-z]+@1\.00|nothing|-", r["it lies on"]), r
        assert (r["it lies on"] == "-") == (float(r["best elsewhere"]) == 0.0), r
