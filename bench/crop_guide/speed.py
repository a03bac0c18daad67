"""Frame time of the committed (guided) model and the same model unguided, in turns: folded, one thread, one
taught class (so both crop 30 proposals a frame; the guided one also scores the box-head part to pick them).

Run from the repository root: ``.venv/bin/python bench/crop_guide/speed.py`` (output: ``speed.txt``).
"""
import time

import numpy as np
import torch

from shared.detection.model import detect, fold_batchnorm, guide_crops, last_layer, load_checkpoint, sync_crop_need

torch.set_num_threads(1)
rng = np.random.default_rng(0)
frames = [(rng.random((320, 320, 3)) * 255).astype(np.uint8) for _ in range(10)]
guided = load_checkpoint("models/base/aquarium-mnv2-fpn.pt")
models = {"guided": guided, "unguided": guide_crops(guided, 0)}
taught = torch.randn(last_layer(guided).in_features, generator=torch.Generator().manual_seed(0))
for m in models.values():
    with torch.no_grad():  # a taught class, so the crops run as they do on the robot after a head
        last_layer(m).add_class("taught", taught)
    sync_crop_need(m)
    fold_batchnorm(m)
    detect(m, frames[0])  # warm-up
times = {k: [] for k in models}
for _ in range(3):
    for name, m in models.items():
        t0 = time.perf_counter()
        for f in frames:
            detect(m, f)
        times[name].append((time.perf_counter() - t0) / len(frames))
for name, ts in times.items():
    print(f"{name}: {1 / np.median(ts):.2f} frames/s (median of 3 rounds of 10 frames; rounds {', '.join(f'{t * 1000:.0f}' for t in ts)} ms)")
print(f"guided / unguided frame rate: {np.median(times['unguided']) / np.median(times['guided']):.3f}")
