"""shared.detection.roialign: the sparse-product RoIAlign equals torchvision's op (what base training
backpropagates through and what the box head was trained on)."""
from __future__ import annotations

from collections import OrderedDict

import pytest
import torch
from torchvision.ops import MultiScaleRoIAlign, roi_align

from shared.detection.roialign import PyramidRoIAlign, fast_roi_align, roi_align_sparse


def _rois(n_images, h, w, scale, r=200, seed=0):
    """Boxes over and beyond the map: inside, crossing every edge, wholly outside, sub-cell tiny."""
    g = torch.Generator().manual_seed(seed)
    size = torch.tensor([w / scale, h / scale] * 2)
    b = torch.rand(r, 4, generator=g) * size * 1.4 - 0.2 * size
    b[:, 2:] = b[:, :2] + torch.rand(r, 2, generator=g) * size[:2] * 0.6
    b[:8, 2:] = b[:8, :2] + 0.3                        # tiny
    b[8:12] = torch.tensor([-50.0, -50.0, -10.0, -10.0])  # wholly outside
    b[12:16] = torch.cat([size[:2] - 1, size[:2] + 30])  # the far corner
    idx = torch.randint(0, n_images, (r, 1), generator=g).float()
    return torch.cat([idx, b], 1)


@pytest.mark.parametrize("aligned", [False, True])
@pytest.mark.parametrize("c,h,w,scale,out", [(16, 56, 75, 1 / 8, 7), (16, 14, 19, 1 / 32, 7), (64, 14, 19, 1 / 32, 1),
                                             (8, 5, 6, 1 / 4, 3), (4, 1, 1, 1 / 32, 2)])
def test_equals_torchvision_roi_align_on_every_kind_of_box(aligned, c, h, w, scale, out):
    torch.manual_seed(1)
    x = torch.randn(2, c, h, w)
    rois = _rois(2, h, w, scale)
    ref = roi_align(x, rois, out, scale, 2, aligned)
    for layout in (torch.contiguous_format, torch.channels_last):
        got = roi_align_sparse(x.contiguous(memory_format=layout), rois, (out, out), scale, 2, aligned)
        assert got.shape == ref.shape
        assert torch.allclose(got, ref, atol=1e-5, rtol=1e-5), (got - ref).abs().max()
    assert roi_align_sparse(x, rois[:0], (out, out), scale, 2, aligned).shape == (0, c, out, out)


def test_other_sampling_ratios_match_and_an_adaptive_one_is_refused():
    x = torch.randn(1, 8, 20, 20)
    rois = _rois(1, 20, 20, 1 / 8, r=50)
    for k in (1, 3):
        assert torch.allclose(roi_align_sparse(x, rois, (5, 4), 1 / 8, k), roi_align(x, rois, (5, 4), 1 / 8, k), atol=1e-5)
    with pytest.raises(ValueError, match="sampling_ratio"):
        roi_align_sparse(x, rois, (5, 5), 1 / 8, 0)
    # fast_roi_align falls back to torchvision's op for an adaptive ratio
    assert torch.allclose(fast_roi_align(x, rois, 5, 1 / 8, 0), roi_align(x, rois, 5, 1 / 8, 0))


def test_the_pyramid_pooler_equals_torchvision_and_keeps_its_gradient():
    """Same level mapping and values as MultiScaleRoIAlign; with a gradient wanted (base training)
    it is torchvision's op, so the FPN still learns through it."""
    torch.manual_seed(2)
    feats = OrderedDict((str(i), torch.randn(1, 8, 64 // 2 ** i, 80 // 2 ** i)) for i in range(3))
    boxes = [_rois(1, 64, 80, 1 / 4, r=120)[:, 1:].clamp(0, 300).sort(1).values]
    boxes[0][:, 2:] = torch.maximum(boxes[0][:, 2:], boxes[0][:, :2] + 1)
    shapes = [(256, 320)]
    ours = PyramidRoIAlign(list(feats), 7, 2)
    theirs = MultiScaleRoIAlign(list(feats), 7, 2)
    with torch.no_grad():
        assert torch.allclose(ours(feats, boxes, shapes), theirs(feats, boxes, shapes), atol=1e-5)
    leaf = OrderedDict((k, v.clone().requires_grad_(True)) for k, v in feats.items())
    ours(leaf, boxes, shapes).sum().backward()
    assert all(v.grad is not None and v.grad.abs().sum() > 0 for v in leaf.values())
