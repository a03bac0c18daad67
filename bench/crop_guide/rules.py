"""Which proposals should a crop model crop? Imprint (and, with --budget, 30-s AirInteraction r = 3) with the
crop rows chosen by the RPN's order (obj30, the model before), by the taught rows' box-head-part score
(guided30: what DetectorConfig.crop_guide = 30 builds), half and half (mix15), or every proposal (all).

    .venv/bin/python bench/crop_guide/rules.py --checkpoint CKPT_UNGUIDED --out rules_imprint.json
    .venv/bin/python bench/crop_guide/rules.py --checkpoint CKPT_UNGUIDED --budget 30 --rules obj30,guided30,mix15 \
        --seeds 0 1 2 --out a.json     # and --seeds 3 4 beside it

It crops every proposal of the 190 eval photos once and zeroes the ImageNet part of the rows a rule
leaves out (as shared.detection.model.robot_view does for a guided model); eval.fsod's own runs and
shot draws otherwise. "cover": the share of the novel instances that one of the cropped rows reaches
at IoU >= 0.5 with the run's final head."""
import sys, copy, json, time, torch, argparse
torch.set_num_threads(1)
import numpy as np
from types import SimpleNamespace
import eval.fsod as F
import shared.detection.fewshot as FS
from shared.detection.data import EvalCache, load_split, transformed_sample, coco_ap
from shared.detection.model import feature_maps, guide_crops, last_layer, load_checkpoint, read_bgr
from shared.paths import aquarium_dir

ap = argparse.ArgumentParser()
ap.add_argument("--rules", default="obj30,guided30,mix15,all")
ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
ap.add_argument("--shots", type=int, nargs="+", default=[1, 2, 3])
ap.add_argument("--train-crops", default="robot", choices=["robot", "all", "guided"],
                help="a training image's crops: the RPN's best 30 (what the trainer does), every proposal, or (a shot "
                     "image) the 30 its own imprint guides to, cached a second time (charged)")
ap.add_argument("--budget", type=float, default=0)
ap.add_argument("--out", default="/tmp/exp/guided.json")
ap.add_argument("--checkpoint", default="models/base/aquarium-mnv2-fpn.pt")
a = ap.parse_args()
novel = ["puffin", "starfish", "stingray"]; base = ["fish", "jellyfish", "penguin", "shark"]
model = load_checkpoint(a.checkpoint)
if model.config.crop_guide:  # this script picks the rows itself: the same model, unguided
    model = guide_crops(model, 0)
model.eval()
ds = str(aquarium_dir())
train, _ = load_split(ds, ["train"], keep=base + novel)
ev, _ = load_split(ds, ["valid", "test"], keep=base + novel)
t0 = time.time()
props, feats, sizes, in_sizes = [], [], [], []
with torch.inference_mode():
    for im in ev:
        bgr = read_bgr(im.path)
        il, _ = transformed_sample(model, bgr)
        fm = feature_maps(model, il.tensors)
        p, _ = model.rpn(il, fm)
        pool = model.roi_heads.box_roi_pool
        bf = model.roi_heads.box_head(pool(fm, p, il.image_sizes, crop_rows=[torch.arange(len(p[0]))]))
        props.append(p[0]); feats.append(bf); sizes.append(tuple(bgr.shape[:2])); in_sizes.append(il.image_sizes[0])
print(f"eval cache (all rows cropped) {time.time()-t0:.0f} s", flush=True)
FULL = EvalCache(props, feats, sizes, in_sizes)

def select(rule, pred, f):
    n = len(f); split = pred.split
    if rule == "all":
        return torch.arange(n)
    if rule.startswith("obj"):
        return torch.arange(min(int(rule[3:]), n))
    g = f.clone(); g[:, split:] = 0
    with torch.no_grad():
        prob = torch.softmax(pred(g)[0], 1)
    slots = [pred.slot_of(c) for c in novel if pred.slot_of(c) is not None]
    s = prob[:, slots].max(1).values if slots else torch.zeros(n)
    if rule.startswith("guided"):
        return torch.argsort(s, descending=True)[:int(rule[6:])]
    if rule.startswith("mix"):
        k = int(rule[3:]); first = torch.arange(min(k, n))
        s = s.clone(); s[first] = -1
        return torch.cat([first, torch.argsort(s, descending=True)[:30 - len(first)]])
    raise ValueError(rule)

RULE = ["obj30"]
def cache_for(pred):
    fs = []
    for f in FULL.features:
        rows = select(RULE[0], pred, f)
        keep = torch.zeros(len(f), dtype=torch.bool); keep[rows] = True
        g = f.clone(); g[~keep, pred.split:] = 0
        fs.append(g)
    return EvalCache(FULL.proposals, fs, FULL.orig_sizes, FULL.sizes)

from torchvision.ops import box_iou
COVER = [0.0]
def coverage(predictor, ec):
    hit = n = 0
    for im, p, f, hw, size in zip(ev, FULL.proposals, FULL.features, FULL.orig_sizes, FULL.sizes):
        gt = [b for b, l in zip(im.boxes.tolist(), im.labels) if l in novel]
        if not gt:
            continue
        rows = select(RULE[0], predictor, f)
        sy, sx = hw[0] / size[0], hw[1] / size[1]  # proposals are in the transformed input's pixels
        boxes = p[rows] * torch.tensor([sx, sy, sx, sy])
        iou = box_iou(torch.tensor(gt, dtype=torch.float32), boxes)
        hit += int((iou.max(1).values >= 0.5).sum()) if len(boxes) else 0
        n += len(gt)
    return hit / max(n, 1)

orig_eval = F.evaluate
def guided_evaluate(model, ec, eval_imgs, predictor, classes, thresh=None):
    if thresh is not None and set(classes) == set(novel):  # the final evaluation of a run
        COVER[0] = coverage(predictor, ec)
    return orig_eval(model, cache_for(predictor), eval_imgs, predictor, classes, thresh)
F.evaluate = guided_evaluate
if a.train_crops == "all":
    FS.robot_crop_rows = lambda model, n: torch.arange(n)
cache = F.ShotCache(model, train, clock="cpu")
if a.train_crops == "guided":
    from shared.detection.model import guided_crop_rows
    plain_get = F.ShotCache.get

    def guided_get(self, i, box_idx, kind):
        key = (i, tuple(box_idx))
        if kind != "novel" or key in self.memo:
            return plain_get(self, i, box_idx, kind)
        c, dt = plain_get(self, i, box_idx, kind)  # the RPN's best 30 and the boxes
        t = time.thread_time()
        pred = copy.deepcopy(last_layer(model))
        for lab in sorted(set(c.gt_labels)):
            FS.imprint(pred, lab, c.gt_features(lab), c.background_features())
        n = len(c.proposals) - c.n_gt
        rows = guided_crop_rows(pred, c.features[:n, :pred.split].float(), 30, 30)
        saved = FS.robot_crop_rows
        FS.robot_crop_rows = lambda model, m: rows
        try:
            del self.memo[key]
            c2, dt2 = plain_get(self, i, box_idx, kind)
        finally:
            FS.robot_crop_rows = saved
        self.memo[key] = (c2, dt + dt2 + (time.thread_time() - t - dt2))
        return c2, self.memo[key][1]
    F.ShotCache.get = guided_get
args = SimpleNamespace(base_list=base, fixed="base", lr=0.01, regression="base-mean", imprint="centred", arrival=3.0,
                       batch=4, score_thresh=0.5, clock="cpu")
out = []
methods = ["imprint"] + (["air-r3"] if a.budget else [])
for seed in a.seeds:
    for k in a.shots:
        per_class = {c: FS.k_shot_images(train, c, k, seed) for c in novel}
        shots = []
        for j in range(max(len(v) for v in per_class.values())):
            shots += [v[j] for v in per_class.values() if j < len(v)]
        shots_base = [s for c in base for s in FS.k_shot_images(train, c, k, seed + 1000)]
        for rule in a.rules.split(","):
            RULE[0] = rule
            for m in methods:
                cps = [t for t in F.DEFAULT_CHECKPOINTS if t < a.budget] + [a.budget] if a.budget else [0]
                r = F.run_method(m, model, FULL, ev, shots, shots_base, cache, novel, cps, args, seed)
                fin = r["final"]; op = fin["operating"]
                row = dict(seed=seed, k=k, rule=rule, method=m, ap50=round(fin["AP50"], 2),
                           per={c: round(fin["per_class"][c]["AP50"], 1) for c in novel},
                           hit=round(op["hit_rate"] * 100, 1), fa=round(op["false_alarm_rate"] * 100, 1),
                           base=round(r["base_after"]["AP50"], 1), it=r["iterations"], cover=round(100 * COVER[0], 1))
                print(row, flush=True); out.append(row)
                json.dump(out, open(a.out, "w"))
for rule in a.rules.split(","):
    for m in methods:
        for k in a.shots:
            v = [r["ap50"] for r in out if r["rule"] == rule and r["k"] == k and r["method"] == m]
            print(f"{rule:10s} {m:8s} K={k}: AP50 {np.mean(v):.2f} ± {np.std(v):.2f} (n={len(v)})")
