"""Visual memory that scores camera frames for novelty (Wang et al., ECCV 2020).

A frame is a backbone feature cube x (C, H, W); the memory holds N cubes M (N, C, H, W).

* Write: ``w = softmax(gamma_w * tan(pi/2 * D))`` with D the cosine similarity of x with each
  flattened cube, then ``M_i <- (1 - w_i) M_i + w_i x``.
* Read: ``v = softmax(gamma_v * tan(pi/2 * S))`` with S_i the best cosine similarity between x
  and any circular 2-D translation of M_i; the recalled cube is
  ``f = sum_i v_i * roll(M_i, best shift of i)``; confidence = cos(f, x) and the frame's
  interestingness is ``1 - confidence``.

Why it is fast. The state is kept *only* as the cubes' rfft2 spectra. The FFT is linear, so a
write is the same convex combination applied to the spectra (one pass over memory), and a read
needs no forward transform of the memory at all: the correlation with every shift of every cube
is one batched matrix product in the frequency domain, summed over channels before the inverse
transform, so only N small (H, W) inverse FFTs are done; the recalled cube is built in the
frequency domain too (a shift is a phase ramp) with one more batched product and a single
(C, H, W) inverse transform. The shift-0 correlations are exactly the dot products a write needs,
so ``read(x)`` followed by ``write(x)`` of the same frame shares that work (cached by content).
The per-frame cost is a few passes over the spectra, i.e. memory-bandwidth bound.

Everything is float32/complex64 on the CPU; the class is not thread-safe.
"""
from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import Tensor

DEFAULT_EPS = 1e-4
STATE_VERSION = 1
_TINY = 1e-30  # keeps cosines of all-zero cubes/frames at 0 instead of NaN
_INIT_CHUNK = 64  # cubes per chunk when building the spectra, to bound peak memory at large N


class MemoryRead(NamedTuple):
    """Everything a read computes. ``shifts[i] = (dh, dw)`` means f uses
    ``torch.roll(M_i, shifts=(dh, dw), dims=(1, 2))``."""

    recalled: Tensor  # f, (C, H, W) float32
    confidence: float  # cos(f, x)
    similarities: Tensor  # S, (N,) float32, best cosine over all circular shifts
    shifts: Tensor  # (N, 2) int64, the best shift (dh, dw) of every cube
    weights: Tensor  # v, (N,) float32, reading attention


# ----------------------------------------------------------------------------- pure maths


def attention_weights(cosines: Tensor, gamma: float, eps: float = DEFAULT_EPS) -> Tensor:
    """``softmax(gamma * tan(pi/2 * cos))``.

    Cosines are clamped to [-1+eps, 1-eps] first: tan(pi/2) is infinite, and a frame identical
    to a cube (cos = 1) must still give finite weights. softmax subtracts the max, so logits of
    ~gamma/eps are fine in float32.
    """
    clamped = cosines.clamp(-1.0 + eps, 1.0 - eps)
    return torch.softmax(gamma * torch.tan((math.pi / 2) * clamped), dim=-1)


def half_spectrum_multiplicity(h: int, w: int) -> Tensor:
    """How many bins of the full (H, W) spectrum each rfft2 bin stands for (1 or 2), (H, W//2+1).

    Used for Parseval's theorem on half spectra: the columns kw = 0 and, for even W, kw = W/2 are
    their own mirror images; every other column also represents its conjugate twin.
    """
    multiplicity = torch.full((h, w // 2 + 1), 2.0)
    multiplicity[:, 0] = 1.0
    if w % 2 == 0:
        multiplicity[:, -1] = 1.0
    return multiplicity


def shift_phase_ramps(shifts: Tensor, h: int, w: int) -> Tensor:
    """rfft2-domain factors of circular shifts, (H*(W//2+1), N) complex64, row = kh*(W//2+1)+kw.

    ``rfft2(roll(M, (dh, dw)))[kh, kw] = rfft2(M)[kh, kw] * exp(-2 pi i (kh dh / H + kw dw / W))``.
    """
    kh = torch.arange(h, dtype=torch.float64).view(h, 1, 1)
    kw = torch.arange(w // 2 + 1, dtype=torch.float64).view(1, -1, 1)
    dh = shifts[:, 0].to(torch.float64).view(1, 1, -1)
    dw = shifts[:, 1].to(torch.float64).view(1, 1, -1)
    # reduce the angle modulo 2 pi in float64 so large kh*dh products keep their precision
    turns = torch.remainder(kh * dh / h + kw * dw / w, 1.0)
    angle = (-2.0 * math.pi) * turns
    return torch.polar(torch.ones_like(angle), angle).to(torch.complex64).reshape(-1, shifts.shape[0])


def spectra_squared_norms(spectra: Tensor, h: int, w: int) -> Tensor:
    """Squared L2 norms of the cubes behind internal spectra (F, N, C), float64 (N,), by Parseval."""
    per_bin = torch.linalg.vector_norm(torch.view_as_real(spectra).flatten(2), dim=2).double() ** 2
    multiplicity = half_spectrum_multiplicity(h, w).reshape(-1, 1).double()
    return (per_bin * multiplicity).sum(0) / (h * w)


def naive_read(memory_cubes: Tensor, x: Tensor, gamma_v: float = 5.0,
               eps: float = DEFAULT_EPS, dtype: torch.dtype = torch.float64) -> MemoryRead:
    """Slow reference read: tries every one of the H*W circular shifts with torch.roll, no FFT.

    Computed in float64 by default so the tests compare the fast path against something more
    exact than it (pass float32 for a like-for-like timing). Ties between shifts go to the first
    in row-major (dh, dw) order, as in the fast path.
    """
    cubes = torch.as_tensor(memory_cubes).detach().to("cpu", dtype)
    frame = torch.as_tensor(x).detach().to("cpu", dtype)
    if cubes.dim() != 4 or tuple(cubes.shape[1:]) != tuple(frame.shape):
        raise ValueError(f"memory_cubes must be (N, C, H, W) and x (C, H, W) with matching C, H, W; "
                         f"got {tuple(cubes.shape)} and {tuple(frame.shape)}")
    n, _, h, w = cubes.shape
    denominators = (torch.linalg.vector_norm(cubes.flatten(1), dim=1)
                    * torch.linalg.vector_norm(frame)).clamp_min(_TINY)
    best = torch.full((n,), -math.inf, dtype=dtype)
    best_shift = torch.zeros(n, 2, dtype=torch.int64)
    for dh in range(h):
        rolled_h = torch.roll(cubes, shifts=dh, dims=2)
        for dw in range(w):
            rolled = torch.roll(rolled_h, shifts=dw, dims=3)
            cosine = rolled.flatten(1) @ frame.flatten() / denominators
            better = cosine > best
            best = torch.where(better, cosine, best)
            best_shift[better] = torch.tensor([dh, dw])
    weights = attention_weights(best, gamma_v, eps)
    recalled = torch.zeros_like(frame)
    for i in range(n):
        dh, dw = (int(s) for s in best_shift[i])
        recalled += weights[i] * torch.roll(cubes[i], shifts=(dh, dw), dims=(1, 2))
    norms = torch.linalg.vector_norm(recalled) * torch.linalg.vector_norm(frame)
    confidence = float((recalled * frame).sum() / norms.clamp_min(_TINY))
    return MemoryRead(recalled.float(), confidence, best.float(), best_shift, weights.float())


def naive_write(memory_cubes: Tensor, x: Tensor, gamma_w: float = 5.0,
                eps: float = DEFAULT_EPS) -> tuple[Tensor, Tensor]:
    """Slow reference write in float64: returns (new cubes, write weights). Does not mutate."""
    cubes = torch.as_tensor(memory_cubes).detach().to("cpu", torch.float64)
    frame = torch.as_tensor(x).detach().to("cpu", torch.float64)
    flat = cubes.flatten(1)
    cosine = flat @ frame.flatten() / (torch.linalg.vector_norm(flat, dim=1)
                                       * torch.linalg.vector_norm(frame)).clamp_min(_TINY)
    weights = attention_weights(cosine, gamma_w, eps)
    w4 = weights.view(-1, 1, 1, 1)
    return ((1 - w4) * cubes + w4 * frame).float(), weights.float()


# ----------------------------------------------------------------------------- the memory


class _FrameCache(NamedTuple):
    """What the memory computed about one frame, valid while the memory is unchanged."""

    version: int
    frame: Tensor  # private copy of x, to compare content
    spectrum: Tensor  # rfft2(x), internal layout (F, C) complex64
    correlations: Tensor  # (N, H, W): <x, roll(M_i, (dh, dw))>
    frame_norm: float


class VisualMemory:
    """N feature cubes of shape (C, H, W), read and written as in the paper (see module doc).

    Internally the cubes live only as their rfft2 spectra, stored frequency-major as
    ``(H*(W//2+1), N, C)`` complex64 so that every per-frame operation is a batched matrix
    product or one in-place lerp over contiguous memory. ``cubes`` rebuilds the spatial cubes on
    demand (an inverse FFT of the whole memory: do not call it per frame).

    The cubes start as ``init_std`` times seeded standard-normal noise. Their scale relative to
    the features sets how fast the memory learns: a write moves a cube by ``w * (x - M)``, so
    noise much larger than the features takes many writes to wash out, and noise much smaller
    is replaced almost at once.
    """

    #: exact norms are recomputed from the spectra after this many writes, so the cheap O(N)
    #: norm update cannot drift
    norm_refresh_interval = 256
    #: weights below this (absolute for writes, relative to the largest for reads) are skipped:
    #: a write of w < 1e-9 moves a cube by less than float32 resolves, and such read terms
    #: change f far less than float32 rounding does. 0 disables the shortcut (exact sums).
    negligible_weight = 1e-9

    def __init__(self, n: int, c: int, h: int, w: int, gamma_w: float = 5.0, gamma_v: float = 5.0,
                 seed: int = 0, eps: float = DEFAULT_EPS, init_std: float = 1.0):
        for name, value in (("n", n), ("c", c), ("h", h), ("w", w)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        self._n, self._c, self._h, self._w = int(n), int(c), int(h), int(w)
        self.gamma_w, self.gamma_v, self.eps = gamma_w, gamma_v, eps  # validated by the setters
        init_std = _finite_float("init_std", init_std)
        if init_std <= 0.0:
            raise ValueError(f"init_std must be positive, got {init_std}")
        self._half_w = self._w // 2 + 1
        self._bins = self._h * self._half_w

        generator = torch.Generator().manual_seed(int(seed))
        self._spectra = torch.empty(self._bins, self._n, self._c, dtype=torch.complex64)
        self._sq_norms = torch.empty(self._n, dtype=torch.float64)
        with torch.no_grad():
            for start in range(0, self._n, _INIT_CHUNK):
                stop = min(start + _INIT_CHUNK, self._n)
                chunk = torch.randn(stop - start, self._c, self._h, self._w, generator=generator)
                chunk *= init_std
                self._spectra[:, start:stop] = self._to_internal(torch.fft.rfft2(chunk))
                self._sq_norms[start:stop] = chunk.double().flatten(1).square().sum(1)
        self._writes_since_refresh = 0
        self._version = 0
        self._cache: _FrameCache | None = None

    # ------------------------------------------------------------------ properties

    @property
    def n(self) -> int:
        return self._n

    @property
    def shape(self) -> tuple[int, int, int]:
        """(C, H, W) of one cube / one frame."""
        return (self._c, self._h, self._w)

    def __len__(self) -> int:
        return self._n

    def __repr__(self) -> str:
        return (f"VisualMemory(n={self._n}, c={self._c}, h={self._h}, w={self._w}, "
                f"gamma_w={self.gamma_w}, gamma_v={self.gamma_v}, eps={self.eps})")

    @property
    def gamma_w(self) -> float:
        return self._gamma_w

    @gamma_w.setter
    def gamma_w(self, value: float) -> None:
        self._gamma_w = _finite_float("gamma_w", value)

    @property
    def gamma_v(self) -> float:
        return self._gamma_v

    @gamma_v.setter
    def gamma_v(self, value: float) -> None:
        self._gamma_v = _finite_float("gamma_v", value)

    @property
    def eps(self) -> float:
        return self._eps

    @eps.setter
    def eps(self, value: float) -> None:
        value = _finite_float("eps", value)
        if not 0.0 < value < 1.0:
            raise ValueError(f"eps must be in (0, 1), got {value}")
        self._eps = value

    @property
    def cubes(self) -> Tensor:
        """The memory cubes (N, C, H, W) float32, rebuilt from the spectra (a full inverse FFT)."""
        return torch.fft.irfft2(self._to_public(self._spectra), s=(self._h, self._w))

    @property
    def norms(self) -> Tensor:
        """L2 norm of every cube, (N,) float32 (cached, not recomputed)."""
        return self._sq_norms.sqrt().float()

    # ------------------------------------------------------------------ reading and writing

    @torch.no_grad()
    def read(self, x: Tensor) -> tuple[Tensor, float]:
        """Recall the memory's best translated reconstruction f of x; returns (f, cos(f, x))."""
        result = self.read_details(x)
        return result.recalled, result.confidence

    @torch.no_grad()
    def interestingness(self, x: Tensor) -> float:
        """1 - reading confidence: near 0 for a familiar scene, larger for a novel one."""
        return 1.0 - self.read_details(x).confidence

    @torch.no_grad()
    def read_details(self, x: Tensor) -> MemoryRead:
        """``read`` plus the per-cube similarities S, best shifts and reading weights v."""
        frame = self._check_frame(x)
        cache = self._frame_cache(frame)
        n, h, w = self._n, self._h, self._w
        cosines = cache.correlations.reshape(n, h * w) / self._denominators(cache.frame_norm).unsqueeze(1)
        similarities, best_index = cosines.max(dim=1)
        shifts = torch.stack((best_index // w, best_index % w), dim=1)
        weights = attention_weights(similarities, self._gamma_v, self._eps)

        # f = sum_i v_i roll(M_i, shift_i), done as sum_i (v_i * phase ramp_i) * spectrum_i.
        # Cubes whose weight is negligible next to the largest are left out of the sum: once a
        # scene is familiar the softmax of tan is very peaked, and copying the few cubes that
        # matter is far cheaper than streaming the whole memory.
        kept = _significant(weights, self.negligible_weight * float(weights.max()))
        spectra = self._spectra if kept is None else self._spectra.index_select(1, kept)
        kept_shifts = shifts if kept is None else shifts[kept]
        kept_weights = weights if kept is None else weights[kept]
        coefficients = shift_phase_ramps(kept_shifts, h, w) * kept_weights.to(torch.complex64)  # (F, K)
        recalled_spectrum = torch.bmm(coefficients.unsqueeze(1), spectra)  # (F, 1, C)
        recalled_spectrum = recalled_spectrum.reshape(h, self._half_w, self._c).permute(2, 0, 1)
        recalled = torch.fft.irfft2(recalled_spectrum.contiguous(), s=(h, w))
        confidence = _cosine(recalled, frame, cache.frame_norm)
        return MemoryRead(recalled, confidence, similarities, shifts, weights)

    @torch.no_grad()
    def write(self, x: Tensor) -> Tensor:
        """Blend x into every cube by its write weight; returns the weights w (N,).

        The spectra are updated with the same convex combination (FFT is linear) instead of
        being recomputed, and the squared norms with the identity
        ``|(1-w)M + wx|^2 = (1-w)^2 |M|^2 + 2w(1-w) <M, x> + w^2 |x|^2``, using the dot products
        that the similarity needs anyway. Cubes with w below ``negligible_weight`` are left as
        they are (the returned weights are the exact softmax all the same).
        """
        frame = self._check_frame(x)
        cache = self._frame_cache(frame)
        dots = cache.correlations[:, 0, 0].double()  # <x, M_i>: the unshifted correlation
        cosines = (dots / self._denominators(cache.frame_norm).double()).float()
        weights = attention_weights(cosines, self._gamma_w, self._eps)

        frame_real = torch.view_as_real(cache.spectrum).view(self._bins, 1, 2 * self._c)
        kept = _significant(weights, self.negligible_weight)
        if kept is None:
            applied = weights
            spectra_real = torch.view_as_real(self._spectra).view(self._bins, self._n, 2 * self._c)
            spectra_real.lerp_(frame_real, weights.view(1, self._n, 1))
        else:
            # only a few cubes move by more than float32 can resolve: update just those
            applied = torch.zeros_like(weights).index_copy_(0, kept, weights[kept])
            selected = self._spectra.index_select(1, kept)
            torch.view_as_real(selected).view(self._bins, -1, 2 * self._c).lerp_(
                frame_real, weights[kept].view(1, -1, 1))
            self._spectra.index_copy_(1, kept, selected)

        w64 = applied.double()
        self._sq_norms = ((1 - w64) ** 2 * self._sq_norms + 2 * w64 * (1 - w64) * dots
                          + w64 ** 2 * cache.frame_norm ** 2).clamp_min(0.0)
        self._version += 1
        self._cache = None
        self._writes_since_refresh += 1
        if self._writes_since_refresh >= self.norm_refresh_interval:
            self.refresh_norms()
        return weights

    @torch.no_grad()
    def prefill(self, frames: Iterable[Tensor] | Tensor) -> Tensor:
        """Short-term learning: write every frame in order. Accepts a (B, C, H, W) tensor or an
        iterable of (C, H, W) tensors; returns the write weights stacked, (B, N)."""
        if isinstance(frames, (Tensor, np.ndarray)) and frames.ndim != 4:
            raise ValueError(f"prefill expects a (B, C, H, W) batch or an iterable of {self.shape} "
                             f"frames, got an array of shape {tuple(frames.shape)}")
        written = [self.write(frame) for frame in frames]
        return torch.stack(written) if written else torch.empty(0, self._n)

    @torch.no_grad()
    def refresh_norms(self) -> None:
        """Recompute the cached cube norms exactly from the spectra (Parseval)."""
        self._sq_norms = spectra_squared_norms(self._spectra, self._h, self._w)
        self._writes_since_refresh = 0
        self._cache = None

    # ------------------------------------------------------------------ persistence

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue bit-identically: spectra (N, C, H, W//2+1) complex64,
        cubes (N, C, H, W) float32 (for inspection; rebuilt from the spectra), norms, gammas."""
        public_spectra = self._to_public(self._spectra).clone(memory_format=torch.contiguous_format)
        return {
            "version": STATE_VERSION,
            "shape": (self._n, self._c, self._h, self._w),
            "gamma_w": self._gamma_w,
            "gamma_v": self._gamma_v,
            "eps": self._eps,
            "spectra": public_spectra,
            "cubes": torch.fft.irfft2(public_spectra, s=(self._h, self._w)),
            "squared_norms": self._sq_norms.clone(),
            "writes_since_norm_refresh": self._writes_since_refresh,
        }

    @torch.no_grad()
    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore a ``state_dict``. A state with only ``cubes`` (no spectra) is accepted too.

        Raises ValueError, changing nothing, if the state is malformed or was saved from a memory
        of another shape.
        """
        if not isinstance(state, Mapping):
            raise ValueError(f"state must be a mapping from state_dict(), got {type(state).__name__}")
        if state.get("version", STATE_VERSION) != STATE_VERSION:
            raise ValueError(f"unsupported memory state version {state.get('version')!r}, "
                             f"expected {STATE_VERSION}")
        expected = (self._n, self._c, self._h, self._w)
        try:
            saved = tuple(int(v) for v in state["shape"])
        except (KeyError, TypeError, ValueError):
            raise ValueError("memory state has no valid 'shape' (n, c, h, w)") from None
        if saved != expected:
            raise ValueError(f"memory state has shape (n, c, h, w) = {saved} but this memory is "
                             f"{expected}; build VisualMemory{saved} to load it")
        gammas = {key: _finite_float(key, state.get(key, getattr(self, key)))
                  for key in ("gamma_w", "gamma_v", "eps")}

        public_shape = (self._n, self._c, self._h, self._half_w)
        if state.get("spectra") is not None:
            spectra = _checked_tensor(state["spectra"], "spectra", public_shape, torch.complex64)
        elif state.get("cubes") is not None:
            cubes = _checked_tensor(state["cubes"], "cubes", expected, torch.float32)
            spectra = torch.fft.rfft2(cubes)
        else:
            raise ValueError("memory state has neither 'spectra' nor 'cubes'")
        internal = torch.empty(self._bins, self._n, self._c, dtype=torch.complex64)
        internal.copy_(self._to_internal(spectra))  # always a private, contiguous copy
        if state.get("squared_norms") is not None:
            sq_norms = _checked_tensor(state["squared_norms"], "squared_norms", (self._n,),
                                       torch.float64).clone()
        else:
            sq_norms = spectra_squared_norms(internal, self._h, self._w)
        writes_since_refresh = int(state.get("writes_since_norm_refresh", 0))

        old_eps = self._eps
        try:
            self.eps = gammas["eps"]
            self.gamma_w, self.gamma_v = gammas["gamma_w"], gammas["gamma_v"]
        except ValueError:
            self._eps = old_eps
            raise
        self._spectra = internal
        self._sq_norms = sq_norms
        self._writes_since_refresh = writes_since_refresh
        self._version += 1
        self._cache = None

    @classmethod
    def from_state_dict(cls, state: Mapping[str, Any]) -> "VisualMemory":
        """Build a memory of the saved shape and load the state into it."""
        try:
            n, c, h, w = (int(v) for v in state["shape"])
        except (KeyError, TypeError, ValueError):
            raise ValueError("memory state has no valid 'shape' (n, c, h, w)") from None
        memory = cls(n, c, h, w)
        memory.load_state_dict(state)
        return memory

    # ------------------------------------------------------------------ internals

    def _check_frame(self, x: Any) -> Tensor:
        """x as a contiguous float32 CPU tensor of shape (C, H, W), or ValueError."""
        if isinstance(x, np.ndarray):
            x = torch.from_numpy(x)
        if not isinstance(x, Tensor):
            raise ValueError(f"expected a torch.Tensor of shape {self.shape}, got {type(x).__name__}")
        if not x.is_floating_point():
            raise ValueError(f"expected a real floating-point tensor (float32), got dtype {x.dtype}")
        if tuple(x.shape) != self.shape:
            raise ValueError(f"expected a feature cube of shape (C, H, W) = {self.shape}, "
                             f"got {tuple(x.shape)}")
        x = x.detach().to("cpu", torch.float32).contiguous()
        # summing is ~30x cheaper than an elementwise check; only a non-finite sum (NaN/inf
        # present, or an overflow of huge values) needs the exact check
        if not bool(torch.isfinite(x.sum())) and not bool(torch.isfinite(x).all()):
            raise ValueError("feature cube contains NaN or infinite values")
        return x

    def _frame_cache(self, frame: Tensor) -> _FrameCache:
        """FFT of x and its correlation with every shift of every cube, reused between a read and
        a write of the same frame (same content, memory unchanged) because it is half the work."""
        cache = self._cache
        if cache is not None and cache.version == self._version and torch.equal(cache.frame, frame):
            return cache
        h, w, half_w, c = self._h, self._w, self._half_w, self._c
        spectrum = torch.fft.rfft2(frame).permute(1, 2, 0).reshape(self._bins, c)  # (F, C)
        # corr_i[s] = <x, roll(M_i, s)>  <=>  rfft2(corr_i) = sum_c X_c * conj(M_ic).
        # As real arithmetic with X = p + iq and M = a + ib (interleaved [a, b] in memory):
        # Re = [a, b].[p, q], Im = [a, b].[q, -p]. One batched product with two rows, the
        # memory read as a transposed matrix, streams the spectra once at full bandwidth.
        rows = torch.stack((torch.view_as_real(spectrum), torch.view_as_real(-1j * spectrum)))
        rows = rows.reshape(2, self._bins, 2 * c).transpose(0, 1)  # (F, 2, 2C)
        spectra_real = torch.view_as_real(self._spectra).view(self._bins, self._n, 2 * c)
        products = torch.bmm(rows, spectra_real.transpose(1, 2))  # (F, 2, N)
        correlation_spectra = torch.complex(products[:, 0], products[:, 1])  # (F, N)
        correlation_spectra = correlation_spectra.reshape(h, half_w, self._n).permute(2, 0, 1)
        correlations = torch.fft.irfft2(correlation_spectra, s=(h, w))  # (N, H, W)
        frame_norm = float(torch.linalg.vector_norm(frame))
        if not math.isfinite(frame_norm):
            raise ValueError("feature cube is too large: its norm overflows float32")
        self._cache = _FrameCache(self._version, frame.clone(), spectrum.contiguous(),
                                  correlations, frame_norm)
        return self._cache

    def _denominators(self, frame_norm: float) -> Tensor:
        """||x|| * ||M_i|| (N,) float32; circular shifts preserve norms, so one per cube."""
        return (self._sq_norms.sqrt() * frame_norm).clamp_min(_TINY).float()

    def _to_internal(self, spectra: Tensor) -> Tensor:
        """(B, C, H, W//2+1) -> (H*(W//2+1), B, C), the frequency-major layout used internally."""
        return spectra.permute(2, 3, 0, 1).reshape(self._bins, spectra.shape[0], self._c)

    def _to_public(self, spectra: Tensor) -> Tensor:
        """(H*(W//2+1), N, C) -> (N, C, H, W//2+1), the layout rfft2 of the cubes has."""
        return spectra.reshape(self._h, self._half_w, -1, self._c).permute(2, 3, 0, 1)


def _significant(weights: Tensor, threshold: float) -> Tensor | None:
    """Indices of the weights >= threshold, or None when so many remain that gathering them
    would cost more than streaming the whole memory (a gather copies; a full pass only reads)."""
    if threshold <= 0.0:
        return None
    kept = torch.nonzero(weights >= threshold).squeeze(1)
    return kept if kept.numel() <= weights.numel() // 3 else None


def _cosine(a: Tensor, b: Tensor, b_norm: float) -> float:
    """cos(a, b) given ||b||, clamped to [-1, 1] (rounding can overshoot by an ulp)."""
    denominator = max(float(torch.linalg.vector_norm(a)) * b_norm, _TINY)
    return min(1.0, max(-1.0, float(torch.dot(a.flatten(), b.flatten())) / denominator))


def _finite_float(name: str, value: Any) -> float:
    try:
        result = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(result):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return result


def _checked_tensor(value: Any, name: str, shape: tuple[int, ...], dtype: torch.dtype) -> Tensor:
    if not isinstance(value, Tensor):
        raise ValueError(f"memory state '{name}' must be a tensor, got {type(value).__name__}")
    if tuple(value.shape) != shape:
        raise ValueError(f"memory state '{name}' has shape {tuple(value.shape)}, expected {shape}")
    if value.dtype != dtype:
        raise ValueError(f"memory state '{name}' has dtype {value.dtype}, expected {dtype}")
    if not bool(torch.isfinite(torch.view_as_real(value) if value.is_complex() else value).all()):
        raise ValueError(f"memory state '{name}' contains NaN or infinite values")
    return value.detach().to("cpu")
