"""Mission replay: determinism, camera coherence, ordering, box geometry, data set parsing, outputs.

Most tests use a tiny YOLO data set written to a temp folder (textured photos with "fish" and
"shark" rectangles), so they run in seconds and without the real data; the aquarium test skips
when that set is absent.
"""
from __future__ import annotations

import argparse
import json
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest

from cli import args as cli_args
from shared.data import export as replay_cli
from shared.paths import aquarium_dir
from shared.data.datasets import Dataset, DatasetImage, FormatError, load_dataset, parse_data_yaml
from shared.data.images import image_size
from shared.data.replay import MissionReplay, ReplayFrame
from shared.data.synthetic import synthetic_dataset

N_BORING, N_INTERESTING = 24, 6


def _texture(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    base = rng.uniform(30, 220, (4, 5, 3)).astype(np.float32)
    img = cv2.resize(base, (w, h), interpolation=cv2.INTER_CUBIC)
    img += cv2.resize(rng.uniform(-25, 25, (h // 8, w // 8)).astype(np.float32), (w, h))[..., None]
    return np.clip(img, 0, 255).astype(np.uint8)


def _yolo_line(c, x1, y1, x2, y2, w, h) -> str:
    return f"{c} {(x1 + x2) / 2 / w:.6f} {(y1 + y2) / 2 / h:.6f} {(x2 - x1) / w:.6f} {(y2 - y1) / h:.6f}"


@pytest.fixture(scope="module")
def yolo_dir(tmp_path_factory) -> Path:
    """30 images in train (24 fish-only, 6 with a shark) + 2 in valid; label quirks included."""
    root = tmp_path_factory.mktemp("yolo")
    (root / "data.yaml").write_text("train: ../train/images  # comment\nnc: 2\nnames:\n  - fish\n  - 'shark'\n")
    rng = np.random.default_rng(7)
    for split, n in (("train", N_BORING + N_INTERESTING), ("valid", 2)):
        (root / split / "images").mkdir(parents=True)
        (root / split / "labels").mkdir(parents=True)
        for k in range(n):
            w, h = (240, 180) if k % 2 else (200, 200)
            img = _texture(rng, w, h)
            lines = []
            for _ in range(2):
                x1, y1 = int(rng.integers(10, w - 70)), int(rng.integers(10, h - 50))
                cv2.rectangle(img, (x1, y1), (x1 + 39, y1 + 24), (40, 200, 40), -1)
                lines.append(_yolo_line(0, x1, y1, x1 + 40, y1 + 25, w, h))
            if split == "train" and k >= N_BORING:
                x1, y1 = int(w * 0.4), int(h * 0.4)
                cv2.rectangle(img, (x1, y1), (x1 + 29, y1 + 29), (30, 30, 230), -1)
                lines.append(_yolo_line(1, x1, y1, x1 + 30, y1 + 30, w, h))
            name = f"{split}_{k:03d}"
            cv2.imwrite(str(root / split / "images" / f"{name}.jpg"), img)
            text = "\n".join(lines)
            if k % 3:  # most files end with a newline, every third has none
                text += "\n"
            (root / split / "labels" / f"{name}.txt").write_text(text)
    return root


@pytest.fixture(scope="module")
def ds(yolo_dir) -> Dataset:
    return load_dataset(yolo_dir, splits=["train"])


# ---------------------------------------------------------------------------------------------
def test_determinism_and_random_access(ds):
    a = MissionReplay(ds, seed=3, max_images=12)
    b = MissionReplay(ds, seed=3, max_images=12)
    assert len(a) == len(b) > 0
    assert a.interesting_frames() == b.interesting_frames()
    frames_a = list(a)
    for fa, fb in zip(frames_a, b):
        assert isinstance(fa, ReplayFrame)
        assert fa.image.dtype == np.uint8 and fa.image.shape == (320, 320, 3)
        assert fa.image.tobytes() == fb.image.tobytes()
        assert fa.boxes == fb.boxes and fa.labels == fb.labels and fa.source == fb.source
    for i in (len(a) - 1, 0, len(a) // 2, 3):  # random access, cache misses included
        assert a.frame(i).image.tobytes() == frames_a[i].image.tobytes()
        assert a.frame(i).boxes == frames_a[i].boxes
    full = MissionReplay(ds, seed=3)  # max_images only truncates: the short replay is a prefix
    assert len(full) > len(a) and all(full.boxes(i) == a.boxes(i) for i in range(len(a)))
    assert full.frame(len(a) - 1).image.tobytes() == frames_a[-1].image.tobytes()
    c = MissionReplay(ds, seed=4, max_images=12)
    assert len(c) != len(a) or any(c.frame(i).image.tobytes() != frames_a[i].image.tobytes() for i in range(3))


def test_synthetic_determinism():
    a, b = MissionReplay(None, seed=1, max_images=4), MissionReplay(None, seed=1, max_images=4)
    assert [f.image.tobytes() for f in a] == [f.image.tobytes() for f in b]


def test_temporal_coherence(ds):
    rep = MissionReplay(ds, seed=0, max_images=10)
    within, across = [], []
    prev = None
    for fr in rep:
        img = fr.image.astype(np.int16)
        if prev is not None:
            d = float(np.abs(img - prev[0]).mean())
            (within if fr.segment == prev[1] else across).append(d)
        prev = (img, fr.segment)
    assert len(across) == len(rep.segments) - 1
    assert 8 <= min(s.count for s in rep.segments) and max(s.count for s in rep.segments) <= 15
    assert np.median(within) < 0.4 * np.median(across), (np.median(within), np.median(across))


def _runs(flags: list[bool]) -> list[int]:
    runs, n = [], 0
    for f in flags:
        if f:
            runs.append(n)
            n = 0
        else:
            n += 1
    return runs


def test_long_boring_stretches_and_ground_truth(ds):
    rep = MissionReplay(ds, seed=0, interesting_gap=(3, 5))
    flags = [s.interesting_source for s in rep.segments]
    assert sum(flags) >= 3
    assert all(3 <= r <= 5 for r in _runs(flags)), _runs(flags)
    # ground truth == frames whose visible boxes include an interesting class
    gt = []
    for fr in rep:
        assert fr.interesting == ("shark" in fr.labels)
        assert fr.interesting == any(rep.class_names[c] in rep.interesting_classes for c in fr.class_ids)
        if fr.interesting:
            gt.append(fr.index)
        assert (fr.boxes, fr.class_ids) == rep.boxes(fr.index)
    assert gt == rep.interesting_frames() and gt
    # probability mode is deterministic too
    p1, p2 = (MissionReplay(ds, seed=5, interesting_gap=0.3) for _ in range(2))
    assert [s.image_index for s in p1.segments] == [s.image_index for s in p2.segments]


def test_boxes_inside_frame_and_follow_the_crop(ds):
    rep = MissionReplay(ds, seed=2, size=(256, 192), max_images=8)
    w, h = rep.size
    for i in range(len(rep)):
        boxes, cls = rep.boxes(i)
        for x1, y1, x2, y2 in boxes:
            assert 0 <= x1 < x2 <= w and 0 <= y1 < y2 <= h
            assert x2 - x1 >= 4 and y2 - y1 >= 4
        # recompute from the crop window: output = (source - window origin) * scale
        x0, y0, xe, ye = rep.window(i)
        s = w / (xe - x0)
        assert abs((ye - y0) * s - h) < 1e-6
        expected = []
        for c, bx1, by1, bx2, by2 in rep.source_of(i).boxes:
            t = np.array([(bx1 - x0) * s, (by1 - y0) * s, (bx2 - x0) * s, (by2 - y0) * s])
            cl = np.clip(t, 0, [w, h, w, h])
            cw, ch = cl[2] - cl[0], cl[3] - cl[1]
            if cw >= 4 and ch >= 4 and cw * ch >= 0.25 * (t[2] - t[0]) * (t[3] - t[1]):
                expected.append((c, *cl))
        assert len(expected) == len(boxes)
        for (c, *e), b, cb in zip(expected, boxes, cls):
            assert c == cb and np.allclose(e, b)


def test_pixels_and_boxes_agree(tmp_path):
    """A white rectangle on black: its bright pixels in every frame match the frame's box."""
    img = np.zeros((200, 300, 3), np.uint8)
    img[60:110, 120:200] = 255  # continuous box (120, 60, 200, 110)
    cv2.imwrite(str(tmp_path / "target.png"), img)
    ds = Dataset(["target"], [DatasetImage(tmp_path / "target.png", 300, 200, [(0, 120.0, 60.0, 200.0, 110.0)])],
                 tmp_path, "yolo")
    moved = False
    for seed in range(4):
        rep = MissionReplay(ds, seed=seed, boring_classes=[], frames_per_image=(10, 10), blur=(0, 0), noise=(0, 0))
        assert len(rep) == 10 and rep.interesting_classes == ("target",)
        centres = []
        for fr in rep:
            ys, xs = np.nonzero(fr.image[..., 0] > 127)
            (bx1, by1, bx2, by2), = fr.boxes
            assert abs(xs.min() - bx1) <= 1.0 and abs(xs.max() + 1 - bx2) <= 1.0
            assert abs(ys.min() - by1) <= 1.0 and abs(ys.max() + 1 - by2) <= 1.0
            centres.append(((bx1 + bx2) / 2, (by1 + by2) / 2))
        moved |= float(np.hypot(*np.subtract(centres[0], centres[-1]))) > 5
        steps = np.hypot(*np.diff(np.array(centres), axis=0).T)
        assert steps.max() < 40  # smooth: no jumps within a camera move
    assert moved


# ---------------------------------------------------------------------------------------------
def test_yolo_parsing(yolo_dir, ds):
    assert ds.class_names == ["fish", "shark"] and ds.format == "yolo"
    assert len(ds.images) == N_BORING + N_INTERESTING
    assert [im.path.name for im in ds.images] == sorted(im.path.name for im in ds.images)
    # files with and without a final newline all give every box
    assert all(len(im.boxes) == (3 if k >= N_BORING else 2) for k, im in enumerate(ds.images))
    im = ds.images[1]
    assert (im.width, im.height) == (240, 180) == image_size(im.path)
    c, x1, y1, x2, y2 = im.boxes[0]
    assert c == 0 and abs((x2 - x1) - 40) < 0.01 and abs((y2 - y1) - 25) < 0.01
    both = load_dataset(yolo_dir)  # default: all splits, train first
    assert [i.split for i in both.images] == ["train"] * 30 + ["valid"] * 2
    assert [i.split for i in load_dataset(yolo_dir / "data.yaml", splits=["valid"]).images] == ["valid"] * 2
    with pytest.raises(ValueError, match="split 'test' not found"):
        load_dataset(yolo_dir, splits=["test"])


def test_yolo_bad_lines_unreadable_images_and_errors(tmp_path):
    root = tmp_path / "bad"
    (root / "train" / "images").mkdir(parents=True)
    (root / "train" / "labels").mkdir(parents=True)
    (root / "classes.txt").write_text("fish\nshark")  # no data.yaml: classes.txt fallback
    cv2.imwrite(str(root / "train" / "images" / "a.jpg"), np.full((50, 80, 3), 90, np.uint8))
    cv2.imwrite(str(root / "train" / "images" / "b.jpg"), np.full((50, 80, 3), 90, np.uint8))  # no label file
    (root / "train" / "images" / "c.jpg").write_bytes(b"this is not a jpeg")
    lab = root / "train" / "labels" / "a.txt"
    lab.write_text("0 0.5 0.5 0.2 0.2\n0 0.5 0.5\nx 0.1 0.1 0.1 0.1\n7 0.5 0.5 0.1 0.1\n1 0.5 0.5 0 0\n1 0.25 0.5 0.1 0.2")
    with pytest.warns(UserWarning, match="problem"):
        d = load_dataset(root)
    assert d.class_names == ["fish", "shark"]
    assert [p.path.name for p in d.images] == ["a.jpg", "b.jpg"] and d.skipped == 1
    assert [b[0] for b in d.images[0].boxes] == [0, 1] and d.images[1].boxes == []
    assert d.dropped_boxes == 1  # the zero-size box: counted, not an error
    assert sum("a.txt line 2" in w for w in d.warnings) == 1 and sum("a.txt line 3" in w for w in d.warnings) == 1
    assert sum("a.txt line 4" in w and "class 7 is not in the 2 class names" in w for w in d.warnings) == 1
    assert any("c.jpg" in w for w in d.warnings)
    with pytest.raises(ValueError, match=r"a\.txt line 2"):
        load_dataset(root, strict=True)
    with pytest.raises(FileNotFoundError, match="nowhere"):
        load_dataset(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="empty"):
        load_dataset(tmp_path / "empty")
    (tmp_path / "broken.json").write_text("{not json")
    with pytest.raises(ValueError, match="broken.json"):
        load_dataset(tmp_path / "broken.json")
    with pytest.raises(ValueError, match="unknown interesting"):
        MissionReplay(d, interesting_classes=["whale"])


@pytest.mark.parametrize("text, names", [
    ("names: ['fish', 'jellyfish', \"sea, lion\"]\nnc: 3", ["fish", "jellyfish", "sea, lion"]),
    ("nc: 2\nnames: [fish,\n  shark]  # two", ["fish", "shark"]),
    ("names:\n- fish\n- shark # big\n\ntrain: x", ["fish", "shark"]),
    ("names:\n  1: shark\n  0: fish\nval: y", ["fish", "shark"]),
    ("names: {0: fish, 1: 'shark'}", ["fish", "shark"]),
    ("names: ['sea: lion', \"a # b\", 'no']  # quoted: kept as written", ["sea: lion", "a # b", "no"]),
    ("names:\n  '1': shark\n  '0': fish", ["fish", "shark"]),
    ("train: a\nval: b\n", None),
    ("", None),
])
def test_yaml_names_forms(text, names):
    assert parse_data_yaml(text)[0] == names


@pytest.mark.parametrize("text, where, words", [
    ("names: [fish, shark\nnc: 2", "data.yaml", "not valid YAML at line 2"),
    ("- fish\n- shark", "data.yaml", "expected keys such as 'names:'"),
    ("names: fish", "data.yaml names", "expected a list or a mapping"),
    ("names: [fish, no, shark]", "data.yaml names[1]", "expected a class name, got bool False"),
    ("names: [fish, 3]", "data.yaml names[1]", "got int 3"),
    ("names: {0: fish, 2: shark}", "data.yaml names", "class indices 0..1"),
    ("names: []", "data.yaml names", "no class names"),
    ("nc: two\nnames: [fish]", "data.yaml nc", "expected a number of classes, got 'two'"),
    ("nc: 3\nnames: [fish, shark]", "data.yaml nc", "3 but names lists 2 classes"),
])
def test_yaml_errors_name_the_place(text, where, words):
    with pytest.raises(FormatError) as e:
        parse_data_yaml(text)
    assert e.value.where == where and words in e.value.message


def test_a_bad_data_yaml_stops_loading_and_nc_disagreeing_is_named(yolo_dir, tmp_path):
    root = tmp_path / "copy"
    (root / "train" / "images").mkdir(parents=True)
    for im in sorted((yolo_dir / "train" / "images").iterdir())[:2]:
        (root / "train" / "images" / im.name).write_bytes(im.read_bytes())
    (root / "data.yaml").write_text("names: [fish, 'shark'\n")
    with pytest.raises(ValueError, match=r"copy/data\.yaml: not valid YAML"):
        load_dataset(root)
    (root / "data.yaml").write_text("nc: 3\nnames: [fish, shark]\n")
    with pytest.raises(ValueError, match=r"data\.yaml nc: 3 but names lists 2 classes"):
        load_dataset(root, strict=True)
    with pytest.warns(UserWarning, match="3 but names lists 2 classes; using the names"):
        assert load_dataset(root).class_names == ["fish", "shark"]


def test_coco_round_trip(ds, tmp_path):
    rep = MissionReplay(ds, seed=1, max_images=6, size=(160, 128))
    rep.write_frames(tmp_path / "frames", jpeg_quality=95)
    rep.write_coco(tmp_path / "boxes.coco.json")
    doc = json.loads((tmp_path / "boxes.coco.json").read_text())
    assert {"images", "annotations", "categories"} <= doc.keys()
    assert doc["images"][0]["file_name"] == "frame_000000.jpg" and doc["images"][0]["width"] == 160
    assert all(a["iscrowd"] == 0 and len(a["bbox"]) == 4 and a["area"] > 0 for a in doc["annotations"])
    for back in (load_dataset(tmp_path / "boxes.coco.json"),  # frames/ found beside the JSON
                 load_dataset(tmp_path / "boxes.coco.json", images_dir=tmp_path / "frames")):
        assert back.format == "coco" and back.class_names == rep.class_names
        assert len(back.images) == len(rep)
        for i, im in enumerate(back.images):
            boxes, cls = rep.boxes(i)
            assert [b[0] for b in im.boxes] == cls
            assert np.allclose([b[1:] for b in im.boxes], boxes, atol=1e-3) if boxes else im.boxes == []
            assert (im.width, im.height) == (160, 128)
    again = MissionReplay(tmp_path / "boxes.coco.json", boring_classes=["fish"], max_images=2)
    assert len(again) > 0 and again.frame(0).image.shape == (320, 320, 3)
    with pytest.raises(FileNotFoundError):
        load_dataset(tmp_path / "boxes.coco.json", images_dir=tmp_path / "nope")


def test_unreadable_image_at_render_time_is_skipped(tmp_path):
    ims = []
    for k in range(3):
        p = tmp_path / f"{k}.jpg"
        cv2.imwrite(str(p), np.full((100, 100, 3), 60 * k, np.uint8))
        ims.append(DatasetImage(p, 100, 100, [(1, 20.0, 20.0, 80.0, 80.0)]))
    rep = MissionReplay(Dataset(["fish", "crab"], ims, tmp_path, "yolo"), seed=0, frames_per_image=(8, 8))
    assert len(rep.interesting_frames()) == 24
    gone = rep.source_of(8).path
    gone.unlink()
    with pytest.warns(UserWarning, match="could not decode"):
        frames = list(rep)
    assert len(frames) == 24 and rep.decode_failures == 1
    assert all(not f.interesting and f.boxes == [] for f in frames[8:16])
    assert rep.interesting_frames() == list(range(8)) + list(range(16, 24))


def test_synthetic_when_dataset_missing(monkeypatch, tmp_path):
    monkeypatch.setenv("AIRINT_DATASET", str(tmp_path / "missing"))
    rep = MissionReplay.default(seed=0, max_images=8)
    assert rep.synthetic and "SYNTHETIC STREAM" in rep.description and "no data set found" in rep.description
    fr = rep.frame(0)
    assert fr.source == "synthetic" and fr.image.shape == (320, 320, 3)
    assert (fr.image[:20].min(axis=2) > 230).sum() > 50  # the white label is drawn on the frame
    full = MissionReplay.default(seed=0)
    assert full.synthetic and full.interesting_frames()
    shapes = {l for s in full.segments if s.interesting_source for l in
              (full.class_names[b[0]] for b in full.dataset.images[s.image_index].boxes)}
    assert shapes - {"fish"}
    assert synthetic_dataset(0).class_names[0] == "fish"


def test_aquarium_loads():
    root = aquarium_dir()
    if not root.exists():
        pytest.skip(f"aquarium data set not found at {root}")
    d = load_dataset(root)
    assert d.class_names == ["fish", "jellyfish", "penguin", "puffin", "shark", "starfish", "stingray"]
    assert len(d.images) == 638 and d.skipped == 0
    assert [sum(i.split == s for i in d.images) for s in ("train", "valid", "test")] == [448, 127, 63]
    rep = MissionReplay(d, seed=0, max_images=30)
    flags = [s.interesting_source for s in rep.segments]
    assert 2 <= sum(flags) and all(5 <= r <= 10 for r in _runs(flags))
    assert rep.frame(0).image.shape == (320, 320, 3)


def test_write_outputs(ds, tmp_path):
    rep = MissionReplay(ds, seed=0, max_images=3, size=(96, 64))
    rep.write_frames(tmp_path / "f")
    files = sorted((tmp_path / "f").glob("frame_*.jpg"))
    assert len(files) == len(rep) and files[0].name == "frame_000000.jpg"
    assert cv2.imread(str(files[-1])).shape == (64, 96, 3)
    for name in ("m.avi", "m.mp4"):
        rep.write_frames(tmp_path / name)
        cap = cv2.VideoCapture(str(tmp_path / name))
        n, shape = 0, None
        while True:
            ok, img = cap.read()
            if not ok:
                break
            n, shape = n + 1, img.shape
        cap.release()
        assert n == len(rep) and shape == (64, 96, 3)
    gt = rep.write_ground_truth(tmp_path / "gt" / "interesting.txt").read_text()
    assert gt == "".join(f"{i}\n" for i in rep.interesting_frames())
    assert all(line.isdigit() for line in gt.splitlines())


def test_cli_export_and_errors(tmp_path, capsys, yolo_dir):
    parser = argparse.ArgumentParser(prog="airint replay export")
    cli_args.replay_export(parser)
    args = parser.parse_args(["--out", str(tmp_path / "o"), "--dataset", "synthetic", "--max-images", "3",
                              "--size", "96x64", "--seed", "2"])
    assert replay_cli.run(args) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1 and "SYNTHETIC" in out[0] and "interesting" in out[0]
    assert (tmp_path / "o" / "boxes.coco.json").is_file() and (tmp_path / "o" / "interesting.txt").is_file()
    assert len(list((tmp_path / "o" / "frames").glob("*.jpg"))) == len(replay_cli.replay_from_args(args))
    args = parser.parse_args(["--out", str(tmp_path / "v"), "--dataset", str(yolo_dir), "--splits", "train",
                              "--boring", "fish", "--interesting", "shark", "--max-images", "2", "--video"])
    assert replay_cli.run(args) == 0 and (tmp_path / "v" / "mission.mp4").stat().st_size > 0
    capsys.readouterr()
    for bad in (["--dataset", str(tmp_path / "missing")], ["--dataset", str(yolo_dir), "--interesting", "whale"]):
        assert replay_cli.run(parser.parse_args(["--out", str(tmp_path / "e"), *bad])) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert err[-1].startswith("airint replay export: error:")
    with pytest.raises(SystemExit):
        parser.parse_args(["--out", "x", "--size", "big"])
    assert all(a.help for a in parser._actions)
