"""`airint eval fsod` end to end on a few real photos: runs, curves, resume, merge, bad settings."""
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import json

import pytest

from shared.paths import aquarium_dir, base_checkpoint
from shared.vision.weights import weights_path

CHECKPOINT = base_checkpoint()


@pytest.fixture(scope="module", autouse=True)
def needs_data():
    if not weights_path().exists() or not (aquarium_dir() / "train").is_dir() or not CHECKPOINT.exists():
        pytest.skip("needs the ImageNet weights (make setup), the base checkpoint and the aquarium data set")


def run(*argv):
    from cli import args as cli_args
    from eval import fsod as eval_fsod
    p = argparse.ArgumentParser()
    cli_args.eval_fsod(p)
    return eval_fsod.run(p.parse_args([str(a) for a in argv]))


# the budget covers caching the shot photos (the default model reads them at 448 px) and some steps
SMALL = ("--shots", 1, "--ratio", 3, "--methods", "air,imprint", "--budget", 20, "--checkpoints", 10, 20,
         "--arrival", 0.1, "--max-eval-images", 4)


def test_runs_resume_and_merge(tmp_path, capsys):
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    first = run(*SMALL, "--seeds", 1, "--json", a, "--plot", tmp_path / "a.png")
    assert [(r["seed"], r["shots"], r["method"]) for r in first["runs"]] == [(0, 1, "air-r3"), (0, 1, "imprint")]
    air = first["summary"]["1shot/air-r3"]
    assert air["curve_t"] == [10.0, 20.0] and air["iterations"] > 0 and air["seeds"] == 1
    assert first["clock"] == "cpu" and first["fixed"] == "base" and first["imprint"] == "centred"
    assert "| 1 | air-r3 | 1 |" in first["table"] and "base AP before fine-tuning" in first["table"]
    op = first["runs"][0]["final"]["operating"]
    assert op["thresh"] == 0.5 and set(op["per_class"]) == {"puffin", "starfish", "stingray"}
    assert all(v["images"] + v["others"] == 4 for v in op["per_class"].values())
    assert (tmp_path / "a.png").stat().st_size > 1000 and not (tmp_path / "a.json.partial").exists()
    saved = json.loads(a.read_text())
    assert saved["runs"] == json.loads(json.dumps(first["runs"]))

    # resume: nothing left to run, the same numbers come back
    again = run(*SMALL, "--seeds", 1, "--json", a, "--resume")
    assert "resuming with 2 finished runs" in capsys.readouterr().err
    assert again["summary"]["1shot/air-r3"]["novel_AP50"] == air["novel_AP50"]

    # another seed in another file, then one table of both
    run(*SMALL, "--seeds", 1, "--first-seed", 1, "--json", b)
    both = run("--merge", a, b, "--json", tmp_path / "ab.json")
    assert both["seeds"] == [0, 1] and both["summary"]["1shot/air-r3"]["seeds"] == 2
    assert len(both["runs"]) == 4 and json.loads((tmp_path / "ab.json").read_text())["merged_from"] == [str(a), str(b)]

    # results made with other settings are refused, with what differs
    other = json.loads(b.read_text())
    other["budget_s"] = 300.0
    (tmp_path / "c.json").write_text(json.dumps(other))
    with pytest.raises(SystemExit, match="budget_s"):
        run("--merge", a, tmp_path / "c.json", "--json", tmp_path / "ac.json")
    with pytest.raises(SystemExit, match="budget_s"):
        run(*SMALL, "--budget", 1.0, "--seeds", 1, "--json", a, "--resume")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(SystemExit, match="not a results file"):
        run("--merge", a, tmp_path / "bad.json")
    with pytest.raises(SystemExit, match="no such results file"):
        run("--merge", a, tmp_path / "missing.json")


def test_base_pool_is_the_trainers_standing_pool(tmp_path):
    """--base-pool N: AirInteraction's mixture draws from an N-shot base set cached before its clock
    (as the trainer's pool, trainer.base_shots); a method of its own, so its runs merge with the rest."""
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    plain = run(*SMALL, "--seeds", 1, "--json", a)
    pooled = run(*SMALL, "--seeds", 1, "--base-pool", 3, "--methods", "air", "--json", b)
    assert [r["method"] for r in pooled["runs"]] == ["air-r3-pool3"]
    own, more = plain["runs"][0]["base_images"], pooled["runs"][0]["base_images"]
    assert plain["runs"][0]["method"] == "air-r3" and more > own >= 1 and pooled["runs"][0]["iterations"] > 0
    both = run("--merge", a, b, "--json", tmp_path / "ab.json")
    assert {"1shot/air-r3", "1shot/air-r3-pool3", "1shot/imprint"} <= set(both["summary"])
    with pytest.raises(SystemExit, match="--base-pool must be >= 0"):
        run(*SMALL, "--seeds", 1, "--base-pool", -1)


def test_operating_point_counts_images_hit_and_false_alarms():
    import numpy as np
    import torch

    from shared.detection.data import LabelledImage
    from eval.fsod import operating_point

    star = LabelledImage("a.jpg", 100, 100, np.array([[10, 10, 50, 50]], np.float32), ["starfish"])
    empty = LabelledImage("b.jpg", 100, 100, np.zeros((0, 4), np.float32), [])
    names = ["__background__", "fish", "starfish"]

    def det(boxes, scores, labels):
        return {"boxes": torch.tensor(boxes, dtype=torch.float32).reshape(-1, 4), "scores": torch.tensor(scores),
                "labels": torch.tensor(labels, dtype=torch.int64)}

    hit = det([[12, 10, 50, 52], [60, 60, 90, 90]], [0.6, 0.9], [2, 1])    # right box, right class
    miss = det([[60, 60, 90, 90]], [0.9], [2])                             # right class, wrong place
    low = det([[12, 10, 50, 52]], [0.4], [2])                              # below the threshold
    none = det([], [], [])
    r = operating_point([star, star, star, empty, empty, empty], [hit, miss, low, low, miss, none],
                        names, ["starfish"], 0.5)
    assert r["per_class"]["starfish"] == {"hit": 1, "images": 3, "false_alarm": 1, "others": 3}
    assert abs(r["hit_rate"] - 1 / 3) < 1e-9 and abs(r["false_alarm_rate"] - 1 / 3) < 1e-9


def test_cpu_clock_needs_one_thread():
    with pytest.raises(SystemExit, match="--threads 1"):
        run(*SMALL, "--seeds", 1, "--threads", 2)


def test_a_checkpoint_class_given_as_novel_is_learned_again_from_its_shots(tmp_path, capsys):
    """--novel shark (a base class of the checkpoint): its trained row goes, so the shots matter."""
    res = run("--base", "fish,jellyfish,penguin", "--novel", "shark", "--shots", 1, "--methods", "imprint",
              "--budget", 1, "--checkpoints", 1, "--max-eval-images", 4, "--seeds", 1)
    assert "shark is one of the checkpoint's classes" in capsys.readouterr().err
    assert res["novel"] == ["shark"] and res["runs"][0]["method"] == "imprint"
    with pytest.raises(SystemExit, match="both base and novel"):
        run("--base", "fish,shark", "--novel", "shark", "--methods", "imprint", "--max-eval-images", 4)


def test_remove_class_frees_the_slot_for_a_new_weight():
    import torch

    from shared.detection.model import CosineBoxPredictor

    pred = CosineBoxPredictor(16, ["a", "b"], novel_capacity=1)
    trained = pred.cls_weight.data[2].clone()
    assert pred.remove_class("b") == 2 and pred.class_names == ["a"] and not pred.active[2]
    assert not torch.equal(pred.cls_weight.data[2], trained)
    assert pred.add_class("b", torch.ones(16)) == 2 and pred.class_names == ["a", "b"]
    with pytest.raises(ValueError):
        pred.remove_class("zebra")


def test_imprint_blend_is_a_setting_old_files_read_as_none(tmp_path):
    """--imprint-blend (trainer.imprint_blend) changes what AirInteraction is scored with: results made with
    another share are refused by --resume, a file from before the setting reads as 0, a share outside [0, 1] is refused."""
    a = tmp_path / "a.json"
    quick = ("--shots", 1, "--ratio", 3, "--methods", "air", "--budget", 5, "--checkpoints", 5, "--arrival", 0.1,
             "--max-eval-images", 2, "--seeds", 1)
    first = run(*quick, "--imprint-blend", 0, "--json", a)
    assert first["imprint_blend"] == 0.0 and first["mirror_shots"] is True
    with pytest.raises(SystemExit, match="imprint_blend"):
        run(*quick, "--json", a, "--resume")  # the default, 0.3
    older = json.loads(a.read_text())
    del older["imprint_blend"]
    a.write_text(json.dumps(older))
    assert len(run(*quick, "--imprint-blend", 0, "--json", a, "--resume")["runs"]) == 1
    with pytest.raises(SystemExit, match="--imprint-blend must be in"):
        run(*quick, "--imprint-blend", 1.5)
