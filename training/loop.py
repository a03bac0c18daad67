"""What both base-training routes share: the learning-rate schedule and one optimizer step."""
from __future__ import annotations

import math


def lr_schedule(args):
    """``lr_at(iteration)``: a linear warm-up then x0.1 at 70 % and 90 % (step), or a short warm-up
    and a cosine decay (cosine)."""
    warm = min(200, args.iters // 10)
    steps = (int(args.iters * 0.7), int(args.iters * 0.9))

    def lr_at(it):
        if args.schedule == "cosine":
            w = min(50, max(1, args.iters // 10))
            return args.lr * ((it + 1) / w if it < w else 0.5 * (1 + math.cos(math.pi * it / args.iters)))
        f = 0.1 ** sum(it >= s for s in steps)
        if it < warm:
            f *= 0.001 + (1 - 0.001) * it / warm
        return args.lr * f

    return lr_at


def take_step(opt, losses: dict, it: int, ema: float | None) -> float:
    """Backpropagate the summed ``losses`` and step; returns the loss's moving average (0.95)."""
    loss = sum(losses.values())
    if not math.isfinite(loss.item()):
        raise RuntimeError(f"loss is {float(loss)} at iteration {it}: lower --lr")
    opt.zero_grad()
    loss.backward()
    opt.step()
    return loss.item() if ema is None else 0.95 * ema + 0.05 * loss.item()
