"""The robot detector's frames/s before and after each 2026-12-18 speed change, in turns in one run
(bench/detector_speed/README.md). Run from the repository root: .venv/bin/python bench/detector_speed/speed.py
(needs var/fpn-semantic3.pt: git show d3b9d2a:models/base/aquarium-mnv2-fpn.pt > var/fpn-semantic3.pt)."""
import torch; torch.set_num_threads(1)
from torchvision.ops import MultiScaleRoIAlign, roi_align
from benchmarks.detector import _images, bench_fps
from shared.detection.model import SEMANTIC, FPNBackbone, SemanticRoIPool, fold_batchnorm, load_checkpoint

class PlainLayout(FPNBackbone):  # the backbone before 2026-12-18: no channels-last
    def forward(self, x):
        taps = self.taps(x)
        out = self.fpn(taps)
        if self.semantic:
            out[SEMANTIC] = self.features[len(self.features) - 1](taps["2"])
        return out

class TorchvisionSemanticPool(SemanticRoIPool):  # the semantic pool before 2026-12-18
    def forward(self, features, proposals, image_shapes):
        pooled = self.levels(features, proposals, image_shapes)
        sem = roi_align(features[SEMANTIC], proposals, self.size, 1.0 / self.stride, sampling_ratio=2, aligned=True)
        return pooled, sem.mean((2, 3))

def torchvision_pools(m):
    m.roi_heads.box_roi_pool.levels.__class__ = MultiScaleRoIAlign
    m.roi_heads.box_roi_pool.__class__ = TorchvisionSemanticPool

# before: semantic 3, plain layout, torchvision's RoIAlign; then one change at a time
ms = [load_checkpoint(p) for p in ("var/fpn-semantic3.pt",) + ("models/base/aquarium-mnv2-fpn.pt",) * 3]
for m in ms:
    fold_batchnorm(m)
for m in ms[:2]:
    m.backbone.__class__ = PlainLayout
for m in ms[:3]:
    torchvision_pools(m)
held = _images()[1]
names = ["before (semantic 3, plain layout, torchvision RoIAlign)", "semantic 1", "+ channels-last", "+ sparse RoIAlign (now)"]
for size in ((320, 320), None):
    fps = bench_fps(ms, held, 30, size)
    print(size or "photos as they are", " | ".join(f"{n}: {f:.2f} ({f / fps[0]:.2f}x)" for n, f in zip(names, fps)))
