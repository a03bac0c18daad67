"""The committed model with other crop settings, for `airint eval fsod --checkpoint`: the same weights and last
layer (base rows are zero on the crop part, so the base detections stay as they are), other crops, so another
model id. Not a supported conversion (the model card is not rewritten): a measurement.

    .venv/bin/python bench/crop_variants/variants.py models/base/aquarium-mnv2-fpn.pt OUT.pt crop=128
    .venv/bin/python bench/crop_variants/variants.py models/base/aquarium-mnv2-fpn.pt OUT.pt crop_context=0.0
    .venv/bin/python bench/crop_variants/variants.py models/base/aquarium-mnv2-fpn.pt OUT.pt crop_top=45 crop_guide=45

Any ``DetectorConfig`` crop field may be set (``crop``, ``crop_top``, ``crop_context``, ``crop_nms``,
``crop_guide``); the model's own checks refuse a bad combination.
"""
import sys
from dataclasses import fields, replace

import torch

from shared.detection.model import _rebuilt, load_checkpoint, model_id, save_checkpoint

CROP_FIELDS = ("crop", "crop_top", "crop_context", "crop_nms", "crop_guide")

torch.set_num_threads(1)
if len(sys.argv) < 4:
    raise SystemExit(__doc__)
src, dst, *settings = sys.argv[1:]
model = load_checkpoint(src)
types = {f.name: type(getattr(model.config, f.name)) for f in fields(model.config)}
changes = {}
for setting in settings:
    name, _, value = setting.partition("=")
    if name not in CROP_FIELDS or not value:
        raise SystemExit(f"expected FIELD=VALUE with FIELD one of {', '.join(CROP_FIELDS)}, got {setting!r}")
    changes[name] = types[name](value)
new = _rebuilt(model, replace(model.config, **changes))  # rebuilding runs the config's own checks
meta = dict(model.meta)
meta.update(model_id=model_id(new), converted_from=model.meta.get("model_id"), crop_changes=changes)
save_checkpoint(new, dst, meta=meta)
print(f"{dst}: model id {meta['converted_from']} -> {meta['model_id']} ({changes})")
