import numpy as np
import pytest

from shared.vision.selection import AdaptiveThreshold, FixedThreshold, MovingAverage, make_selector


def test_moving_average():
    ma = MovingAverage(3)
    assert [ma(x) for x in (3, 6, 9, 0)] == [3, 4.5, 6, 5]
    assert MovingAverage(1)(0.25) == 0.25
    with pytest.raises(ValueError):
        MovingAverage(0)


def test_fixed_threshold():
    sel = FixedThreshold(0.5)
    assert [sel(x) for x in (0.4, 0.5, 0.9)] == [False, True, True]


def test_adaptive_threshold_keeps_target_ratio():
    rng = np.random.default_rng(0)
    sel = AdaptiveThreshold(target_ratio=0.1, window=200, warmup=20)
    picks = [sel(float(x)) for x in rng.random(5000)]
    assert not any(picks[:20])                  # warm-up sends nothing
    assert 0.08 <= np.mean(picks[200:]) <= 0.12


def test_adaptive_threshold_follows_the_scene():
    sel = AdaptiveThreshold(target_ratio=0.1, window=50, warmup=5)
    for x in np.linspace(0.0, 0.1, 60):
        sel(float(x))
    low = sel.threshold
    for x in np.linspace(0.8, 0.9, 60):
        sel(float(x))
    assert sel.threshold > low + 0.5


def test_make_selector_rejects_unknown_mode():
    assert isinstance(make_selector("fixed", 0.3, 0.1, 10, 0), FixedThreshold)
    with pytest.raises(ValueError, match="fixed or adaptive"):
        make_selector("magic", 0.3, 0.1, 10, 0)
    with pytest.raises(ValueError):
        AdaptiveThreshold(target_ratio=0.0)
