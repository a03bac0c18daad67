"""RoIAlign as one sparse x dense product: torchvision's ``roi_align`` (CPU forward), ~3x faster.

torchvision's CPU kernel loops over RoIs, bins, samples and channels one value at a time (single
threaded): 150 proposals at 7x7 on one 128-channel level took 31 ms of a 266-ms robot frame, and
the semantic 1x1 pool on 1280 channels 10 ms. Every output bin is a fixed weighted sum of 16 map
cells (2x2 samples x 4 bilinear corners), so the whole pool is ``M @ F``: ``M`` a CSR matrix with
16 entries a row, ``F`` the map as (cells, channels), which is a free view of a channels-last map
(the pyramid is channels-last, shared.detection.model.FPNBackbone). The sample positions, the
out-of-map rule and the corner clamping are torchvision's, so the result equals ``roi_align`` to
float rounding (tests/test_roialign.py).

Used for inference only (no gradient wanted): base training backpropagates through torchvision's
op, whose results these equal.
"""
from __future__ import annotations

import functools
import warnings

import torch
from torch import Tensor
from torchvision.ops import MultiScaleRoIAlign, roi_align
from torchvision.ops.poolers import _convert_to_roi_format, _filter_input, _setup_scales

# torch warns once a process that CSR support is "beta"; the one CSR op used here (CSR @ dense) is
# checked against torchvision's result by the tests
warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta state", category=UserWarning)


def _axis(start: Tensor, size: Tensor, bins: int, k: int, limit: int):
    """Sample positions along one axis, as torchvision's roi_align computes them: for (R, bins, k)
    samples their low and high cell, the two bilinear weights, and whether the sample is on the map."""
    p = torch.arange(bins, dtype=start.dtype)[None, :, None]
    i = torch.arange(k, dtype=start.dtype)[None, None, :]
    bin_size = (size / bins)[:, None, None]
    y = start[:, None, None] + p * bin_size + (i + 0.5) * bin_size / k
    valid = (y >= -1.0) & (y <= limit)
    y = y.clamp(min=0)
    low = y.floor().long()
    top = low >= limit - 1
    low = torch.where(top, torch.full_like(low, limit - 1), low)
    high = torch.where(top, low, low + 1)
    y = torch.where(top, low.to(y.dtype), y)
    frac = y - low
    return low, high, 1.0 - frac, frac, valid


@functools.lru_cache(maxsize=16)
def _index_maps(ph: int, pw: int, k: int) -> tuple[Tensor, Tensor]:
    """For each of a RoI's ph*pw*k*k*4 matrix entries (bin-major; then sample y, sample x, corner y,
    corner x), its column in the row part and in the column part: fixed by the output size and k."""
    per_bin = k * k * 4
    g = torch.arange(ph * pw * per_bin)
    q, e = g // per_bin, g % per_bin                         # output bin, entry in it
    ky, kx, cy, cx = e // (k * 4), (e // 4) % k, (e // 2) % 2, e % 2
    return (q // pw) * (k * 2) + ky * 2 + cy, (q % pw) * (k * 2) + kx * 2 + cx


def roi_align_sparse(x: Tensor, rois: Tensor, output_size: tuple[int, int], spatial_scale: float,
                     sampling_ratio: int, aligned: bool = False) -> Tensor:
    """``torchvision.ops.roi_align(x, rois, output_size, spatial_scale, sampling_ratio, aligned)`` for
    ``rois`` (R, 5: batch index, x1, y1, x2, y2) and a fixed ``sampling_ratio`` > 0."""
    if sampling_ratio <= 0:
        raise ValueError("roi_align_sparse needs a fixed sampling_ratio > 0")
    n, c, h, w = x.shape
    ph, pw = output_size
    k = int(sampling_ratio)
    r = rois.shape[0]
    if r == 0:
        return x.new_zeros((0, c, ph, pw))
    off = 0.5 if aligned else 0.0
    rois = rois.to(x.dtype)
    x1, y1, x2, y2 = (rois[:, j] * spatial_scale - off for j in range(1, 5))
    rw, rh = x2 - x1, y2 - y1
    if not aligned:
        rw, rh = rw.clamp(min=1.0), rh.clamp(min=1.0)
    ylo, yhi, wylo, wyhi, vy = _axis(y1, rh, ph, k, h)     # (R, ph, k)
    xlo, xhi, wxlo, wxhi, vx = _axis(x1, rw, pw, k, w)     # (R, pw, k)
    # separable: a row part (image offset + y * w; its weight over the sample count) and a column
    # part, (R, bins * k * 2) each; every output bin takes 16 entries (ky, kx, corner y, corner x),
    # gathered from both parts by fixed index maps (broadcasting over seven small dimensions
    # instead ran 20x slower)
    ycol = (rois[:, 0].long()[:, None, None, None] * (h * w) + torch.stack([ylo, yhi], -1) * w).reshape(r, -1)
    wy = (torch.stack([wylo, wyhi], -1) * vy[..., None] / (k * k)).reshape(r, -1)
    xcol = torch.stack([xlo, xhi], -1).reshape(r, -1)
    wx = (torch.stack([wxlo, wxhi], -1) * vx[..., None]).reshape(r, -1)
    per_bin = k * k * 4
    ay, ax = _index_maps(ph, pw, k)
    col = ycol.index_select(1, ay) + xcol.index_select(1, ax)
    val = wy.index_select(1, ay) * wx.index_select(1, ax)
    rows = r * ph * pw
    m = torch.sparse_csr_tensor(torch.arange(0, rows * per_bin + 1, per_bin), col.reshape(-1), val.reshape(-1),
                                size=(rows, n * h * w), check_invariants=False)
    f = x.permute(0, 2, 3, 1).reshape(n * h * w, c)           # a view when x is channels-last
    return (m @ f).view(r, ph, pw, c).permute(0, 3, 1, 2)


def fast_roi_align(x: Tensor, rois: Tensor, output_size, spatial_scale: float, sampling_ratio: int,
                   aligned: bool = False) -> Tensor:
    """The sparse product where no gradient is wanted (inference, caches), torchvision's op otherwise."""
    if isinstance(output_size, int):
        output_size = (output_size, output_size)
    if isinstance(rois, (list, tuple)):  # per-image boxes, as roi_align also accepts them
        rois = _convert_to_roi_format(rois)
    if sampling_ratio > 0 and not (torch.is_grad_enabled() and x.requires_grad):
        return roi_align_sparse(x, rois, tuple(output_size), spatial_scale, sampling_ratio, aligned)
    return roi_align(x, rois, output_size, spatial_scale, sampling_ratio, aligned)


class PyramidRoIAlign(MultiScaleRoIAlign):
    """torchvision's ``MultiScaleRoIAlign`` (same level mapping, no parameters) over :func:`fast_roi_align`."""

    def forward(self, x: dict[str, Tensor], boxes: list[Tensor], image_shapes: list[tuple[int, int]]) -> Tensor:
        levels_in = _filter_input(x, self.featmap_names)
        if self.scales is None or self.map_levels is None:
            self.scales, self.map_levels = _setup_scales(levels_in, image_shapes, self.canonical_scale,
                                                         self.canonical_level)
        rois = _convert_to_roi_format(boxes)
        if len(levels_in) == 1:
            return fast_roi_align(levels_in[0], rois, self.output_size, self.scales[0], self.sampling_ratio)
        levels = self.map_levels(boxes)
        first = levels_in[0]
        out = first.new_zeros((len(rois), first.shape[1], *self.output_size))
        for level, (feature, scale) in enumerate(zip(levels_in, self.scales)):
            idx = torch.where(levels == level)[0]
            if len(idx):
                out[idx] = fast_roi_align(feature, rois[idx], self.output_size, scale, self.sampling_ratio).to(out.dtype)
        return out
