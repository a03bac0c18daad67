"""The detector head on the wire: last layer <-> :class:`shared.wire.protocol.HeadUpdate` (pure).

``head_message`` packs the cosine last layer (class weights, box regression, active mask) as
fp16 or fp32 tensors with dtype and shape, the class names in slot order, the model id and a
sha256 checksum over header and bytes. ``apply_head`` is the robot side: it refuses a head of
another model (model id) or an older/equal version, checks the checksum and shapes, and builds
a complete new predictor before swapping it in, so a frame never sees half a head.

A head given a ``reference`` (the checkpoint's own last layer, which both sides hold: the model
id says so) carries only the rows that differ from it, marked per slot by the bool tensors
``carried`` (class rows) and ``carried_box`` (box regression); the robot takes every other row
from its copy of the checkpoint, and a new class's box regression from the checkpoint's class
mean (:func:`default_box_rows`). With the trainer's defaults (background and base rows fixed,
a new class's regression kept at the base mean) that is one class row per taught class: 3.6 kB
in fp16 for the default model, against 116 kB for the whole layer (issue 17's link budget). It
depends on nothing the robot may have missed (no earlier head), so a lost head costs only
itself. Without the masks a head is whole, as before.

A head may also carry ``thresholds`` (float32, one per slot, NaN: none): the taught classes' score
thresholds calibrated at the base (:mod:`shared.detection.calibrate`), which the robot's detector
then uses in place of its own for those classes.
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


def default_box_rows(reference: CosineBoxPredictor, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The box regression (``4n x R`` weight, ``4n`` bias) a head's slots have unless it carries
    theirs: the reference's own rows for its active slots; for every other slot the mean of its
    active classes' rows, which is where ``CosineBoxPredictor.add_class`` starts a new class and
    where the trainer's default (``regression = "base-mean"``) keeps it."""
    rn, r = reference.num_slots, reference.reg_features
    rw = reference.bbox_pred.weight.detach().view(rn, 4, r)
    rb = reference.bbox_pred.bias.detach().view(rn, 4)
    classes = [i for i in range(1, rn) if bool(reference.active[i])]
    mean_w = rw[classes].mean(0) if classes else torch.zeros(4, r)
    mean_b = rb[classes].mean(0) if classes else torch.zeros(4)
    w, b = mean_w.expand(n, 4, r).clone(), mean_b.expand(n, 4).clone()
    own = [i for i in range(min(n, rn)) if bool(reference.active[i])]
    w[own], b[own] = rw[own], rb[own]
    return w.reshape(4 * n, r), b.reshape(4 * n)


#: Box rows within this of their default are not carried (the default is a mean the robot computes
#: itself: its float rounding may differ from the trainer's in the last bits; fp16 on the wire is 1e-3).
BOX_ATOL = 1e-6


def changed_slots(predictor: CosineBoxPredictor, reference: CosineBoxPredictor) -> tuple[torch.Tensor, torch.Tensor]:
    """Two bools per slot of ``predictor``: an active slot whose class row differs from
    ``reference``'s (or that the reference does not have), and one whose box regression differs
    from :func:`default_box_rows`. Inactive slots never score (``UNUSED_LOGIT``) and their boxes are
    never read, so their rows need not travel."""
    n, m = predictor.num_slots, min(predictor.num_slots, reference.num_slots)
    active = predictor.active.detach().clone().bool()
    if (predictor.in_features, predictor.reg_features) != (reference.in_features, reference.reg_features):
        return active.clone(), active.clone()
    cls = active.clone()
    cls[:m] &= ~(predictor.cls_weight.detach()[:m] == reference.cls_weight.detach()[:m]).all(1)
    dw, db = default_box_rows(reference, n)
    pw, pb = predictor.bbox_pred.weight.detach().view(n, -1), predictor.bbox_pred.bias.detach().view(n, 4)
    same_box = ((pw - dw.view(n, -1)).abs() <= BOX_ATOL).all(1) & ((pb - db.view(n, 4)).abs() <= BOX_ATOL).all(1)
    return cls, active & ~same_box


def head_message(predictor: CosineBoxPredictor, version: int, model_id: str, dtype: str = "float16",
                 iteration: int = 0, stamp: float | None = None,
                 reference: CosineBoxPredictor | None = None) -> HeadUpdate:
    """``predictor`` as head ``version``; with ``reference`` (the checkpoint's last layer) only
    the class rows and box rows that differ from it (:func:`changed_slots`) are carried."""
    w, bw, bb = predictor.cls_weight.detach(), predictor.bbox_pred.weight.detach(), predictor.bbox_pred.bias.detach()
    tensors = {}
    if reference is not None:
        carried, carried_box = changed_slots(predictor, reference)
        rows4 = carried_box.repeat_interleave(4)
        w, bw, bb = w[carried], bw[rows4], bb[rows4]
        tensors["carried"] = _pack(carried, "bool")
        tensors["carried_box"] = _pack(carried_box, "bool")
    tensors.update({"cls_weight": _pack(w, dtype), "bbox_weight": _pack(bw, dtype), "bbox_bias": _pack(bb, dtype),
                    "active": _pack(predictor.active, "bool")})
    own = getattr(predictor, "score_thresholds", {})
    if own:
        thr = torch.full((predictor.num_slots,), float("nan"))
        for name, t in own.items():
            slot = predictor.slot_of(name)
            if slot is not None:
                thr[slot] = float(t)
        tensors["thresholds"] = _pack(thr, "float32")
    names = list(predictor.slot_names)
    return HeadUpdate(version=int(version), model_id=model_id, slot_names=names, scale=float(predictor.scale),
                      tensors=tensors, checksum=head_checksum(version, model_id, names, predictor.scale, tensors),
                      stamp=time.time() if stamp is None else float(stamp), iteration=int(iteration))


def _unpack(t: dict) -> torch.Tensor:
    arr = np.frombuffer(t["data"], dtype=_NP[t["dtype"]]).reshape(t["shape"])
    return torch.from_numpy(arr.copy()).to(torch.bool if t["dtype"] == "bool" else torch.float32)


def _mask(msg: HeadUpdate, name: str, n: int) -> torch.Tensor:
    if name not in msg.tensors:
        return torch.ones(n, dtype=torch.bool)
    t = _unpack(msg.tensors[name])
    if t.dtype != torch.bool or tuple(t.shape) != (n,):
        raise HeadRejected(f"{name}: expected {n} bools (one per slot), got {msg.tensors[name]['dtype']} "
                           f"{tuple(t.shape)}")
    return t


def predictor_from_head(msg: HeadUpdate, like: CosineBoxPredictor) -> CosineBoxPredictor:
    """A new fp32 predictor holding the head (checksum and shapes checked against ``like``, the
    checkpoint's own last layer: its feature width and, for a semantic model, its split; a head
    that carries only some rows takes the others from it, :func:`changed_slots`)."""
    if head_checksum(msg.version, msg.model_id, msg.slot_names, msg.scale, msg.tensors) != msg.checksum:
        raise HeadRejected("checksum mismatch")
    need, optional = {"cls_weight", "bbox_weight", "bbox_bias", "active"}, {"carried", "carried_box", "thresholds"}
    if not need <= set(msg.tensors) <= need | optional:
        raise HeadRejected(f"tensors {sorted(msg.tensors)}, expected {sorted(need)} (and optionally "
                           f"{' and '.join(sorted(optional))})")
    w, bw, bb, act = (_unpack(msg.tensors[k]) for k in ("cls_weight", "bbox_weight", "bbox_bias", "active"))
    n, d, r = len(msg.slot_names), like.in_features, like.reg_features
    carried = _mask(msg, "carried", n)
    carried_box = _mask(msg, "carried_box", n) if "carried_box" in msg.tensors else carried
    if act.dtype != torch.bool:
        raise HeadRejected(f"active: expected bools, got {msg.tensors['active']['dtype']}")
    k, kb = int(carried.sum()), int(carried_box.sum())
    if tuple(w.shape) != (k, d) or tuple(bw.shape) != (4 * kb, r) or tuple(bb.shape) != (4 * kb,) \
            or tuple(act.shape) != (n,):
        raise HeadRejected(f"tensor shapes {tuple(w.shape)}, {tuple(bw.shape)}, {tuple(bb.shape)}, {tuple(act.shape)} "
                           f"do not fit {n} slots ({k} class rows and {kb} box rows carried) of {d} features "
                           f"({r} for the box regression)")
    m = min(n, like.num_slots)
    if bool((act[m:] & ~carried[m:]).any()):
        raise HeadRejected(f"an active slot beyond this model's last layer ({like.num_slots} slots) is not carried")
    if k < n:  # class rows not carried are the checkpoint's (zeros for an inactive slot it lacks)
        full_w = torch.zeros(n, d)
        with torch.no_grad():
            full_w[:m] = like.cls_weight[:m]
        full_w[carried] = w
        w = full_w
    if kb < n:  # box rows not carried are their defaults
        full_bw, full_bb = default_box_rows(like, n)
        rows4 = carried_box.repeat_interleave(4)
        full_bw[rows4], full_bb[rows4] = bw, bb
        bw, bb = full_bw, full_bb
    p = CosineBoxPredictor(d, [], novel_capacity=n - 1, scale=msg.scale, split=like.split)
    with torch.no_grad():
        p.cls_weight.copy_(w)
        p.bbox_pred.weight.copy_(bw)
        p.bbox_pred.bias.copy_(bb)
    p.active = act.clone()
    p.slot_names = list(msg.slot_names)
    p.score_thresholds = _thresholds(msg, act, n)
    return p.eval()


def _thresholds(msg: HeadUpdate, active: torch.Tensor, n: int) -> dict[str, float]:
    """The head's calibrated thresholds by class name (active slots with a number)."""
    if "thresholds" not in msg.tensors:
        return {}
    spec = msg.tensors["thresholds"]
    if spec["dtype"] not in ("float16", "float32"):
        raise HeadRejected(f"thresholds: expected floats, got {spec['dtype']}")
    t = _unpack(spec)
    if tuple(t.shape) != (n,):
        raise HeadRejected(f"thresholds: expected {n} (one per slot), got {tuple(t.shape)}")
    given = ~torch.isnan(t)
    if bool(((t[given] < 0) | (t[given] > 1)).any()):
        raise HeadRejected("thresholds: a score threshold outside [0, 1]")
    return {msg.slot_names[i]: float(t[i]) for i in range(n) if bool(given[i]) and bool(active[i]) and msg.slot_names[i]}


def apply_head(model, msg: HeadUpdate, model_id: str, current_version: int,
               reference: CosineBoxPredictor | None = None) -> CosineBoxPredictor:
    """Swap ``msg``'s head into ``model`` (one attribute assignment) or raise :class:`HeadRejected`.

    ``reference``: the checkpoint's last layer (a copy kept before the first head replaced it);
    without it, the model's current last layer, which is right only until a head is applied."""
    if msg.model_id != model_id:
        raise HeadRejected(f"model id {msg.model_id} is not this robot's model {model_id}")
    if msg.version <= current_version:
        raise HeadRejected(f"version {msg.version} is not newer than the applied {current_version}")
    p = predictor_from_head(msg, reference if reference is not None else last_layer(model))
    model.roi_heads.box_predictor = p  # atomic: the next frame uses the whole new head
    return p
