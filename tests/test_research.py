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
def test_same_object_boxes_the_annotated_stingray_again_and_lower_thresholds_box_more(capsys):
    from research import probe_same_object

    # the default replay's first 50 photos hold two moves over stingrays (photos 31 and 45): the
    # first is annotated, the second is the "other move of the class"
    assert probe_same_object.main(probe_args("--novel", "stingray", "--max-photos", 50, "--max-moves", 1,
                                             "--iterations", 3, "--thresholds", 0.5, 0.1,
                                             "--false-alarm-every", 50)) == 0
    captured = capsys.readouterr()
    m = re.match(r"1 camera moves over photos of stingray; false alarms on (\d+) frames without them; "
                 r"3 iterations, r = 3\n", captured.out)
    assert m and int(m.group(1)) > 5, captured.out
    assert re.search(r"probe: move 31 \(stingray\): \d+ of 10 later frames hit at 0.5, "
                     r"other moves of the class hit \d of 1", captured.err), captured.err
    rows = table(captured.out)
    assert [(r["threshold"], r["class"], r["moves"]) for r in rows] == [
        ("0.5", "stingray", "1"), ("0.5", "all", "1"), ("0.1", "stingray", "1"), ("0.1", "all", "1")]
    cols = ["later frames hit", "moves with a hit", "other moves of the class hit", "false alarms"]
    at = {r["threshold"]: [percent(r[c]) for c in cols] for r in rows if r["class"] == "all"}
    assert at["0.5"] == [percent(r[c]) for r in rows if r["class"] == "stingray" and r["threshold"] == "0.5"
                         for c in cols]  # one class: "all" is that class
    assert all(lo >= hi for lo, hi in zip(at["0.1"], at["0.5"]))  # a lower threshold boxes no less
    later_hit, move_hit = at["0.1"][:2]
    assert later_hit > 0 and move_hit == 1.0  # the annotated stingray is boxed again in its own move
