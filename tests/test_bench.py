"""`make bench`'s default-mission figures and its markdown table (a short stream)."""
import os
from types import SimpleNamespace

os.environ.setdefault("OMP_NUM_THREADS", "1")

from shared.config import load_config
from benchmarks.runner import bench_mission, write_markdown


def results_of(**parts) -> dict:
    """A results.json as `make bench` writes it: a fixed machine and filter, and ``parts``."""
    return {"machine": {"processor": "x", "cpus": 2, "torch": "t", "torch_threads": 1, "date": "d"},
            "filter": {"input_size": 320, "memory_size": 100, "frames_per_s": 20.0, "target_frames_per_s": 20,
                       "backbone_ms_median": 36.0, "memory_ms_median": 7.0, "memory_to_backbone": 0.19,
                       "feature_shape": [320, 10, 10]},
            "memory": {}, "mission": {}, "detector": {"skipped": "no checkpoint"}, **parts}


def test_default_mission_figures_and_table(tmp_path):
    cfg = load_config(env={})
    mi = bench_mission(cfg, max_frames=60)
    assert mi["frames"] == 60 and 0 <= mi["sent"] <= 60
    assert abs(mi["send_ratio"] - mi["sent"] / 60) < 1e-9 and 0.0 <= mi["bytes_ratio"] <= 1.0
    if mi["interesting"]:
        assert set(mi["aucop"]) == set(mi["aucop_random"]) and len(mi["aucop"]) == 3
        assert all(0.0 <= v <= 1.0 for v in mi["aucop"].values())
    results = results_of(mission=mi)
    write_markdown(results, tmp_path / "README.md")
    text = (tmp_path / "README.md").read_text()
    assert f"default mission ({mi['frames']} frames" in text and "detector | skipped: no checkpoint" in text
    assert ("AUC-OP delta 1 / 2 / 4" in text) == bool(mi["interesting"])


def test_detector_rows_name_the_bare_imprint_beside_the_default(tmp_path):
    det = {"input_size": 320, "threads": 1, "detector_fps_320_1thread": 8.5, "finetune_it_per_s": 250.0,
           "full_forward_it_per_s": 2.2, "annotation_to_detection_s": None, "annotation_to_any_box_s": 1.2,
           "annotation_to_robot_head_s": 0.8, "head_payload_bytes": 77000, "head_payload_bytes_20_classes": 108000,
           "bare_imprint": {"annotation_to_detection_s": 1.01, "annotation_to_any_box_s": 0.81,
                            "annotation_to_robot_head_s": 0.4},
           "annotation_to_detection_by_class": {
               "puffin": {"annotation_to_detection_s": None, "annotation_to_any_box_s": None,
                          "annotation_to_robot_head_s": 1.9},
               "starfish": {"annotation_to_detection_s": 2.5, "annotation_to_any_box_s": 2.25,
                            "annotation_to_robot_head_s": 1.75}}}
    results = results_of(detector=det)
    write_markdown(results, tmp_path / "README.md")
    rows = [r for r in (tmp_path / "README.md").read_text().splitlines() if "annotation -> robot-side box" in r
            or "bare imprint" in r or "not trained on" in r]
    assert len(rows) == 3
    assert "| none in 60 s (1.20; 0.80) | <= 15 |" in rows[0]
    assert rows[1].endswith("| puffin none in 60 s (none in 60 s; 1.90); starfish 2.50 (2.25; 1.75) | <= 15 |")
    assert "first_head_iters = 0" in rows[2] and "| 1.01 (0.81; 0.40) |" in rows[2]
    # results written before the per-class figures existed still render
    old = {k: v for k, v in det.items() if k != "annotation_to_detection_by_class"}
    write_markdown(results_of(detector=old), tmp_path / "old.md")
    assert "not trained on" not in (tmp_path / "old.md").read_text()


def test_the_bench_teaches_every_class_the_checkpoint_lacks(tmp_path):
    import cv2
    import numpy as np

    from benchmarks.detector import novel_classes
    from shared.detection.model import CosineBoxPredictor

    names = ["fish", "jellyfish", "penguin", "shark", "puffin", "starfish", "stingray"]
    (tmp_path / "data.yaml").write_text(f"names: {names}\n")
    for sub in ("images", "labels"):
        (tmp_path / "train" / sub).mkdir(parents=True)
    cv2.imwrite(str(tmp_path / "train" / "images" / "a.jpg"), np.full((64, 64, 3), 128, np.uint8))
    (tmp_path / "train" / "labels" / "a.txt").write_text("0 0.5 0.5 0.2 0.2\n")

    def model(classes):  # all novel_classes reads of a model is its last layer (roi_heads.box_predictor)
        return SimpleNamespace(roi_heads=SimpleNamespace(box_predictor=CosineBoxPredictor(8, classes)))

    assert novel_classes(model(names[:4]), tmp_path) == names[4:]  # in the data set's order
    assert novel_classes(model(names[2:5]), tmp_path) == ["fish", "jellyfish", "starfish", "stingray"]
    assert novel_classes(model(names), tmp_path) == []


def test_protocol_figures_keep_the_wire_bytes_and_name_the_bad_field(tmp_path):
    from benchmarks.protocol import bench_protocol, markdown_table

    pr = bench_protocol(budget_s=0.2)
    ours = pr["candidates"]["declared (shared/wire/protocol.py)"]
    assert ours["errors"] == {"seq": "seq: -1 out of range [0, 9223372036854775807]",
                              "robot": "robot: 'a/b' is not an id of 1-64 characters [A-Za-z0-9_-]",
                              "boxes": "boxes[0].label: empty"}
    for row in pr["candidates"].values():  # every candidate is a fair one: same bytes, refuses each bad field
        assert row["scene_bytes_identical"] and row["frame_bytes_identical"]
        assert "ACCEPTED" not in row["errors"].values() and row["scene_decode_us"] > 0
    assert 25_000 < pr["jpeg_bytes"] < 40_000 and len(markdown_table(pr)) == 4 + len(pr["candidates"])
    results = results_of(protocol=pr)
    write_markdown(results, tmp_path / "README.md")
    rows = [r for r in (tmp_path / "README.md").read_text().splitlines() if r.startswith("| wire ")]
    assert len(rows) == 2 and all("shared/wire/protocol.py (" in r and "pydantic" in r for r in rows)


def test_the_link_rows_give_the_budget_and_every_key(tmp_path):
    link = {"mission": "10 aquarium images x 2 passes at 6 fps, clean link, k = 1, seed 0", "scenes": 20,
            "scene_bytes": 400_000, "link_bytes": 480_000, "link_to_scene_bytes": 1.2, "budget": 1.3,
            "by_key": [{"name": "scene", "direction": "up", "key": "airint/robot1/scene/**", "messages": 20,
                        "bytes": 404_000},
                       {"name": "framing, declarations, keep-alive, ping", "direction": "down", "key": "",
                        "messages": None, "bytes": 76_000}]}
    results = results_of(link=link)
    write_markdown(results, tmp_path / "README.md")
    rows = [r for r in (tmp_path / "README.md").read_text().splitlines() if r.startswith("| link bytes")]
    assert rows == ["| link bytes / the scenes' JPEG bytes, short mission (10 aquarium images x 2 passes at 6 fps, "
                    "clean link, k = 1, seed 0; 20 scenes) | 1.20 | <= 1.3 |",
                    "| link bytes up: `airint/robot1/scene/**` | 404.0 kB, 20 messages | |",
                    "| link bytes down: framing, declarations, keep-alive, ping | 76.0 kB | |"]
    results["link"] = {"skipped": "needs the aquarium data set"}
    write_markdown(results, tmp_path / "README.md")
    assert "| link bytes by key | skipped: needs the aquarium data set | |" in (tmp_path / "README.md").read_text()
