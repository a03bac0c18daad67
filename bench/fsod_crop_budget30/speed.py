"""Frame time of the robot's folded model with the crops on, for crop sizes and counts, against the
RoI-averaged model (docs/detector.md, "Crops"), in turns, one thread: .venv/bin/python bench/fsod_crop_budget30/speed.py"""
import time, copy, glob, torch, numpy as np, cv2
torch.set_num_threads(1)
from shared.detection.model import load_checkpoint, add_crop, fold_batchnorm, detect, read_bgr
m = load_checkpoint('models/base/aquarium-mnv2-fpn.pt')
ims = [cv2.resize(read_bgr(f), (320, 320)) for f in sorted(glob.glob("../shared/data/aquarium/valid/images/*"))[:10]]
models = {"semantic1": m}
for size, top in ((64, 30), (96, 30), (128, 30), (64, 60), (96, 60)):
    models[f"crop{size}-top{top}"] = add_crop(m, size, top)
for k, v in models.items():
    v.eval(); fold_batchnorm(v)
    if k != "semantic1": v.roi_heads.box_roi_pool.wanted = True
t = {k: 0.0 for k in models}
for rep in range(2):
    for k, v in models.items():
        t0 = time.perf_counter()
        for im in ims: detect(v, im, 0.5)
        if rep: t[k] += time.perf_counter() - t0
for k in models:
    print(k, f"{len(ims)/t[k]:.2f} fps", f"ratio {t['semantic1']/t[k]:.2f}")
