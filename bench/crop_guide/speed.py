"""Frame rate of the committed (guided) model and the same model unguided, taking turns frame by frame
(`make bench`'s own timer, ``benchmarks.detector.bench_fps``): folded, one thread, 320x320 camera frames of
the 6 valid photos with stingrays, one class imprinted from a train photo's stingrays, so both crop 30
proposals a frame (the guided one also scores the box-head part to pick them).

Run from the repository root: ``.venv/bin/python bench/crop_guide/speed.py > bench/crop_guide/speed.txt``.
"""
import copy

import torch

from benchmarks.detector import _images, _with_taught_class, bench_fps
from shared.detection.model import fold_batchnorm, guide_crops, load_checkpoint

torch.set_num_threads(1)
shots, photos = _images()
guided = load_checkpoint("models/base/aquarium-mnv2-fpn.pt")
models = {"guided": guided, "unguided": guide_crops(guided, 0)}
robots = []
for m in models.values():
    robot = copy.deepcopy(m)
    fold_batchnorm(robot)
    robots.append(_with_taught_class(robot, m, shots[0]))
fps = bench_fps(robots, photos, n=120, size=(320, 320))
for name, f in zip(models, fps):
    print(f"{name}: {f:.2f} frames/s (median frame time of 120 frames, the two models in turns)")
print(f"guided / unguided frame rate: {fps[0] / fps[1]:.3f}")
