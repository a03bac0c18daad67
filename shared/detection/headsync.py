"""The detector head on the wire: last layer <-> :class:`shared.wire.protocol.HeadUpdate` (pure).

``head_message`` packs the cosine last layer (class weights, box regression, active mask) as
fp16 or fp32 tensors with dtype and shape, the class names in slot order, the model id and a
sha256 checksum over header and bytes. ``apply_head`` is the robot side: it refuses a head of
another model (model id) or an older/equal version, checks the checksum and shapes, and builds
a complete new predictor before swapping it in, so a frame never sees half a head.
"""
from __future__ import annotations

import hashlib
import time

import numpy as np
import torch

from shared.detection.model import CosineBoxPredictor, last_layer
from shared.wire.protocol import HeadUpdate

_NP = {"float16": np.float16, "float32": np.float32, "bool": np.bool_}
_TORCH = {"float16": torch.float16, "float32": torch.float32, "bool": torch.bool}


class HeadRejected(ValueError):
    """A head the robot will not apply; ``str(e)`` says why (logged by the detector)."""


def head_checksum(version: int, model_id: str, slot_names, scale: float, tensors: dict) -> str:
    h = hashlib.sha256()
    h.update(repr((int(version), str(model_id), list(slot_names), float(scale))).encode())
    for k in sorted(tensors):
        t = tensors[k]
        h.update(repr((k, t["dtype"], list(t["shape"]))).encode())
        h.update(t["data"])
    return h.hexdigest()


def _pack(t: torch.Tensor, dtype: str) -> dict:
    arr = t.detach().cpu().numpy().astype(_NP[dtype])
    return {"dtype": dtype, "shape": list(arr.shape), "data": arr.tobytes()}


def head_message(predictor: CosineBoxPredictor, version: int, model_id: str, dtype: str = "float16",
                 iteration: int = 0, stamp: float | None = None) -> HeadUpdate:
    tensors = {"cls_weight": _pack(predictor.cls_weight, dtype),
               "bbox_weight": _pack(predictor.bbox_pred.weight, dtype),
               "bbox_bias": _pack(predictor.bbox_pred.bias, dtype),
               "active": _pack(predictor.active, "bool")}
    names = list(predictor.slot_names)
    return HeadUpdate(version=int(version), model_id=model_id, slot_names=names, scale=float(predictor.scale),
                      tensors=tensors, checksum=head_checksum(version, model_id, names, predictor.scale, tensors),
                      stamp=time.time() if stamp is None else float(stamp), iteration=int(iteration))


def _unpack(t: dict) -> torch.Tensor:
    arr = np.frombuffer(t["data"], dtype=_NP[t["dtype"]]).reshape(t["shape"])
    return torch.from_numpy(arr.copy()).to(torch.bool if t["dtype"] == "bool" else torch.float32)


def predictor_from_head(msg: HeadUpdate, like: CosineBoxPredictor) -> CosineBoxPredictor:
    """A new fp32 predictor holding the head (checksum and shapes checked against ``like``, the
    model's own last layer: its feature width and, for a semantic model, its split)."""
    if head_checksum(msg.version, msg.model_id, msg.slot_names, msg.scale, msg.tensors) != msg.checksum:
        raise HeadRejected("checksum mismatch")
    need = {"cls_weight", "bbox_weight", "bbox_bias", "active"}
    if set(msg.tensors) != need:
        raise HeadRejected(f"tensors {sorted(msg.tensors)}, expected {sorted(need)}")
    w, bw, bb, act = (_unpack(msg.tensors[k]) for k in ("cls_weight", "bbox_weight", "bbox_bias", "active"))
    n, d, r = len(msg.slot_names), like.in_features, like.reg_features
    if tuple(w.shape) != (n, d) or tuple(bw.shape) != (4 * n, r) or tuple(bb.shape) != (4 * n,) \
            or tuple(act.shape) != (n,):
        raise HeadRejected(f"tensor shapes {tuple(w.shape)}, {tuple(bw.shape)}, {tuple(bb.shape)}, {tuple(act.shape)} "
                           f"do not fit {n} slots of {d} features ({r} for the box regression)")
    p = CosineBoxPredictor(d, [], novel_capacity=n - 1, scale=msg.scale, split=like.split)
    with torch.no_grad():
        p.cls_weight.copy_(w)
        p.bbox_pred.weight.copy_(bw)
        p.bbox_pred.bias.copy_(bb)
    p.active = act.clone()
    p.slot_names = list(msg.slot_names)
    return p.eval()


def apply_head(model, msg: HeadUpdate, model_id: str, current_version: int) -> CosineBoxPredictor:
    """Swap ``msg``'s head into ``model`` (one attribute assignment) or raise :class:`HeadRejected`."""
    if msg.model_id != model_id:
        raise HeadRejected(f"model id {msg.model_id} is not this robot's model {model_id}")
    if msg.version <= current_version:
        raise HeadRejected(f"version {msg.version} is not newer than the applied {current_version}")
    p = predictor_from_head(msg, last_layer(model))
    model.roi_heads.box_predictor = p  # atomic: the next frame uses the whole new head
    return p
