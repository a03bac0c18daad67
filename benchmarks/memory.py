"""Per-frame cost of the visual memory, for the project's benchmark runner.

The frames are random, so every read and write is a cache miss and the attention weights are
spread over all cubes: this is the worst case (no negligible-weight shortcut applies). A familiar
scene, whose weights are peaked, costs less.
"""
from __future__ import annotations

import statistics
import time

import torch

from shared.vision.memory import VisualMemory, attention_weights, naive_read


def uncached_fft_read(cubes: torch.Tensor, x: torch.Tensor, gamma_v: float = 5.0,
                      eps: float = 1e-4) -> tuple[torch.Tensor, float]:
    """A straightforward FFT read without the memory's caches: transforms every cube again,
    multiplies per channel, then shifts the cubes one by one. A baseline for the speed-up only."""
    n, _, h, w = cubes.shape
    products = torch.fft.rfft2(x).unsqueeze(0) * torch.fft.rfft2(cubes).conj()
    correlations = torch.fft.irfft2(products.sum(1), s=(h, w))
    norms = cubes.flatten(1).norm(dim=1) * x.norm()
    similarities, best = (correlations.flatten(1) / norms.unsqueeze(1)).max(dim=1)
    weights = attention_weights(similarities, gamma_v, eps)
    recalled = sum(weights[i] * torch.roll(cubes[i], shifts=(int(best[i]) // w, int(best[i]) % w),
                                           dims=(1, 2))
                   for i in range(n))
    confidence = torch.nn.functional.cosine_similarity(recalled.flatten(), x.flatten(), dim=0)
    return recalled, float(confidence)


def _median_ms(durations: list[float]) -> float:
    return statistics.median(durations) * 1e3


def bench_memory(sizes=(100, 500, 1000), c: int = 1280, h: int = 10, w: int = 10,
                 repeats: int = 20, seed: int = 0, naive_repeats: int = 3,
                 threads: int | None = 1) -> dict:
    """Median wall time of ``read`` and ``write`` for every memory size in ``sizes``.

    Returns ``{"N=100": {"read_ms", "write_ms", "read_then_write_ms"}, ...}``.
    ``read_then_write_ms`` is the per-frame cost of a pipeline that scores a frame and then
    memorises it (the write reuses the read's correlations). The N=100 entry (when measured)
    also has ``naive_read_ms`` (brute force over all shifts, float32, ``naive_repeats`` runs),
    ``read_speedup`` = naive / FFT read, and ``uncached_fft_read_ms`` /
    ``speedup_vs_uncached_fft`` for an FFT read that transforms every cube each time.
    ``threads`` sets torch's intra-op threads for the run (restored afterwards); None leaves
    them as they are.
    """
    previous_threads = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        generator = torch.Generator().manual_seed(seed)
        frames = [torch.rand(c, h, w, generator=generator) for _ in range(repeats)]
        results: dict[str, dict[str, float]] = {}
        for n in sizes:
            memory = VisualMemory(n, c, h, w, seed=seed)
            memory.read(frames[0])  # warm-up: first-touch page faults, FFT plans
            memory.write(frames[0])
            reads, writes, steps = [], [], []
            for frame in frames:
                other = frame + 1e-3  # a different frame: the write below cannot reuse its work
                start = time.perf_counter()
                memory.read(other)
                reads.append(time.perf_counter() - start)
                start = time.perf_counter()
                memory.write(frame)
                writes.append(time.perf_counter() - start)
            for frame in [frame.flip(1) for frame in frames]:  # frames not yet written
                start = time.perf_counter()
                memory.interestingness(frame)
                memory.write(frame)
                steps.append(time.perf_counter() - start)
            entry = {"read_ms": _median_ms(reads), "write_ms": _median_ms(writes),
                     "read_then_write_ms": _median_ms(steps)}
            if n == 100 and naive_repeats > 0:
                cubes = memory.cubes
                naive = []
                for frame in frames[:naive_repeats]:
                    start = time.perf_counter()
                    naive_read(cubes, frame, memory.gamma_v, memory.eps, dtype=torch.float32)
                    naive.append(time.perf_counter() - start)
                entry["naive_read_ms"] = _median_ms(naive)
                entry["read_speedup"] = entry["naive_read_ms"] / entry["read_ms"]
                uncached = []
                for frame in frames[:naive_repeats]:
                    start = time.perf_counter()
                    uncached_fft_read(cubes, frame, memory.gamma_v, memory.eps)
                    uncached.append(time.perf_counter() - start)
                entry["uncached_fft_read_ms"] = _median_ms(uncached)
                entry["speedup_vs_uncached_fft"] = entry["uncached_fft_read_ms"] / entry["read_ms"]
            results[f"N={n}"] = entry
            del memory
        return results
    finally:
        torch.set_num_threads(previous_threads)
