"""`make bench`'s default-mission figures and its markdown table (a short stream)."""
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

from shared.config import load_config
from services.bench import bench_mission, write_markdown


def test_default_mission_figures_and_table(tmp_path):
    cfg = load_config(env={})
    mi = bench_mission(cfg, max_frames=60)
    assert mi["frames"] == 60 and 0 <= mi["sent"] <= 60
    assert abs(mi["send_ratio"] - mi["sent"] / 60) < 1e-9 and 0.0 <= mi["bytes_ratio"] <= 1.0
    if mi["interesting"]:
        assert set(mi["aucop"]) == set(mi["aucop_random"]) and len(mi["aucop"]) == 3
        assert all(0.0 <= v <= 1.0 for v in mi["aucop"].values())
    results = {"machine": {"processor": "x", "cpus": 2, "torch": "t", "torch_threads": 1, "date": "d"},
               "filter": {"input_size": 320, "memory_size": 100, "frames_per_s": 20.0, "target_frames_per_s": 20,
                          "backbone_ms_median": 36.0, "memory_ms_median": 7.0, "memory_to_backbone": 0.19,
                          "feature_shape": [320, 10, 10]},
               "memory": {}, "mission": mi, "detector": {"skipped": "no checkpoint"}}
    write_markdown(results, tmp_path / "README.md")
    text = (tmp_path / "README.md").read_text()
    assert f"default mission ({mi['frames']} frames" in text and "detector | skipped: no checkpoint" in text
    assert ("AUC-OP delta 1 / 2 / 4" in text) == bool(mi["interesting"])
