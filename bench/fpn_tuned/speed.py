"""Frame time of the first-stage and the tuned default model in turns: folded, one thread, one taught class.

Run from the repository root: ``.venv/bin/python bench/fpn_tuned/speed.py`` (output: ``speed.txt``).
"""
import time

import numpy as np
import torch

from shared.detection.model import detect, fold_batchnorm, last_layer, load_checkpoint, sync_crop_need

torch.set_num_threads(1)
rng = np.random.default_rng(0)
frames = [(rng.random((320, 320, 3)) * 255).astype(np.uint8) for _ in range(10)]
models = {}
for name, path in (("stage1", "models/base/aquarium-mnv2-fpn-stage1.pt"), ("tuned", "models/base/aquarium-mnv2-fpn.pt")):
    m = load_checkpoint(path)
    with torch.no_grad():  # a taught class, so the crops run as they do on the robot after a head
        last_layer(m).add_class("taught", torch.randn(last_layer(m).in_features))
    sync_crop_need(m)
    fold_batchnorm(m)
    detect(m, frames[0])  # warm-up
    models[name] = m
times = {k: [] for k in models}
for _ in range(3):
    for name, m in models.items():
        t0 = time.perf_counter()
        for f in frames:
            detect(m, f)
        times[name].append((time.perf_counter() - t0) / len(frames))
for k, v in times.items():
    print(k, "frames/s", round(1 / min(v), 2), [round(1 / x, 2) for x in v],
          "crops on:", models[k].roi_heads.box_roi_pool.wanted)
