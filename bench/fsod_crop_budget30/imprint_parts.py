"""Imprint only, no fine-tuning: novel AP50 and the operating point of a crop model (docs/detector.md, "Crops").

    .venv/bin/python bench/fsod_crop_budget30/imprint_parts.py CKPT OUT.json [both,crop-only,head-only]

CKPT: add_crop(load_checkpoint(the 2026-12-18 model), SIZE, TOP) saved (README.md)."""
import sys, copy, json, torch
torch.set_num_threads(1)
from types import SimpleNamespace
from eval.fsod import ShotCache, evaluate
from shared.detection.data import build_eval_cache, load_split
from shared.detection.fewshot import k_shot_images, imprint
from shared.detection.model import load_checkpoint, last_layer
from shared.paths import aquarium_dir
ck = sys.argv[1]
VARIANTS = sys.argv[3].split(",") if len(sys.argv) > 3 else ["both"]
novel = ["puffin", "starfish", "stingray"]; base = ["fish", "jellyfish", "penguin", "shark"]
model = load_checkpoint(ck)
ds = str(aquarium_dir())
train, _ = load_split(ds, ["train"], keep=base + novel)
ev, _ = load_split(ds, ["valid", "test"], keep=base + novel)
ec = build_eval_cache(model, ev, progress=False)
cache = ShotCache(model, train)
out = []
for seed in range(3):
    for k in (1, 3):
        shots = [s for c in novel for s in k_shot_images(train, c, k, seed)]
        feats, bgs = {}, {}
        for i, b in shots:
            c, _ = cache.get(i, b, "novel")
            for lab in set(c.gt_labels):
                feats.setdefault(lab, []).append(c.gt_features(lab)); bgs.setdefault(lab, []).append(c.background_features())
        for variant in VARIANTS:
            pred = copy.deepcopy(last_layer(model))
            for lab in novel:
                slot = imprint(pred, lab, torch.cat(feats[lab]), torch.cat(bgs[lab]))
                with torch.no_grad():
                    if variant == "crop-only": pred.cls_weight[slot, :pred.split] = 0
                    if variant == "head-only": pred.cls_weight[slot, pred.split:] = 0
            ap = evaluate(model, ec, ev, pred, novel, 0.5)
            b = evaluate(model, ec, ev, pred, base)
            op = ap["operating"]
            row = dict(seed=seed, k=k, v=variant, ap50=round(ap["AP50"], 2), per={c: round(ap["per_class"][c]["AP50"], 1) for c in novel},
                       hit=round(op["hit_rate"] * 100), fa=round(op["false_alarm_rate"] * 100), base=round(b["AP50"], 1))
            print(row, flush=True); out.append(row)
json.dump(out, open(sys.argv[2], "w"))
