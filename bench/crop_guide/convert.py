"""The committed default model with guided crops (``DetectorConfig.crop_guide``), from the file before.

    .venv/bin/python bench/crop_guide/convert.py models/base/aquarium-mnv2-fpn.pt 30

The weights and the last layer stay as they are (base rows are zero on the crop part, so the base
detections and the base AP on the card stay true: tests/test_fpn.py checks it on a small model);
the config gains ``crop_guide``, so the model id changes. The card is written again from the
file's own record. `make base-model` trains the same model with ``--crop-guide 30`` directly."""
import hashlib
import sys
from pathlib import Path
from types import SimpleNamespace

import torch

from shared.detection.model import guide_crops, last_layer, load_checkpoint, model_id, save_checkpoint
from training.base import write_model_card

torch.set_num_threads(1)
path, guide = Path(sys.argv[1]), int(sys.argv[2])
model = load_checkpoint(path)
if model.config.crop_guide:
    raise SystemExit(f"{path} already guides its crops (crop_guide {model.config.crop_guide})")
new = guide_crops(model, guide)
meta = dict(model.meta)
meta.update(crop_guide=guide, model_id=model_id(new), converted_from=meta["model_id"])
save_checkpoint(new, path, meta=meta)
meta.update(sha256=hashlib.sha256(path.read_bytes()).hexdigest(), bytes=path.stat().st_size)
pred = last_layer(new)
args = SimpleNamespace(novel_capacity=pred.num_slots - 1 - len(meta["base_classes"]), train_splits="train")
write_model_card(path.with_suffix(".md"), path, meta, args)
print(f"{path}: model id {meta['converted_from']} -> {meta['model_id']}, {meta['bytes']} bytes")
