"""Tests of the visual memory: the FFT read against a brute-force reference, and the behaviours
the paper relies on (translation invariance, learning by repetition, no forgetting within N)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from shared.vision.memory import (VisualMemory, attention_weights, naive_read, naive_write,
                           shift_phase_ramps)

torch.set_num_threads(1)

C, H, W = 6, 5, 6


def random_scene(seed: int, shape=(C, H, W)) -> torch.Tensor:
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed))


def exact_memory(n: int, shape=(C, H, W), seed: int = 0, **kwargs) -> VisualMemory:
    """A memory with the negligible-weight shortcut off, for comparisons with the references."""
    memory = VisualMemory(n, *shape, seed=seed, **kwargs)
    memory.negligible_weight = 0.0
    return memory


@pytest.mark.parametrize("shape", [(6, 5, 6), (3, 4, 7), (2, 1, 1), (4, 8, 3)])
def test_fft_read_matches_naive_reference(shape):
    memory = exact_memory(9, shape, seed=1)
    for k in range(4):  # move the cubes away from their initial noise
        memory.write(random_scene(100 + k, shape))
    # a random frame and a shifted, noisy copy of a written scene (so the shift matters)
    frames = [random_scene(7, shape),
              torch.roll(random_scene(101, shape), shifts=(1, 2), dims=(1, 2)) + 0.1 * random_scene(8, shape)]
    for x in frames:
        fast = memory.read_details(x)
        slow = naive_read(memory.cubes, x, gamma_v=memory.gamma_v, eps=memory.eps)
        torch.testing.assert_close(fast.similarities, slow.similarities, atol=1e-5, rtol=0)
        assert torch.equal(fast.shifts, slow.shifts)
        torch.testing.assert_close(fast.weights, slow.weights, atol=1e-5, rtol=1e-4)
        torch.testing.assert_close(fast.recalled, slow.recalled, atol=1e-4, rtol=1e-4)
        assert fast.confidence == pytest.approx(slow.confidence, abs=1e-5)
        f, confidence = memory.read(x)
        torch.testing.assert_close(f, slow.recalled, atol=1e-4, rtol=1e-4)
        assert memory.interestingness(x) == pytest.approx(1.0 - confidence, abs=1e-7)


def test_read_finds_the_shift_and_its_direction():
    memory = exact_memory(5)
    scene = random_scene(3)
    for _ in range(10):
        memory.write(scene)
    x = torch.roll(scene, shifts=(2, 3), dims=(1, 2))
    result = memory.read_details(x)
    best = int(result.similarities.argmax())
    assert tuple(result.shifts[best].tolist()) == (2, 3)
    assert result.similarities[best] > 0.99


def test_write_matches_naive_reference():
    memory = exact_memory(7, seed=2)
    cubes = memory.cubes
    for k in range(6):
        x = random_scene(200 + k) if k % 2 else random_scene(200)  # repeats make weights peaked
        weights = memory.write(x)
        cubes, expected = naive_write(cubes, x, gamma_w=memory.gamma_w, eps=memory.eps)
        torch.testing.assert_close(weights, expected, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(memory.cubes, cubes, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(memory.norms, cubes.flatten(1).norm(dim=1), atol=1e-4, rtol=1e-5)


def test_negligible_weight_shortcut_agrees_with_exact_sums():
    fast, exact = VisualMemory(30, C, H, W, seed=4), exact_memory(30, seed=4)
    scenes = [random_scene(300 + k) for k in range(3)]
    for _ in range(6):  # distinct scenes written repeatedly: peaked weights, shortcut taken
        for scene in scenes:
            torch.testing.assert_close(fast.write(scene), exact.write(scene), atol=1e-6, rtol=0)
    torch.testing.assert_close(fast.cubes, exact.cubes, atol=1e-5, rtol=1e-5)
    x = torch.roll(scenes[1], shifts=(1, 1), dims=(1, 2))
    f_fast, c_fast = fast.read(x)
    f_exact, c_exact = exact.read(x)
    torch.testing.assert_close(f_fast, f_exact, atol=1e-5, rtol=1e-5)
    assert c_fast == pytest.approx(c_exact, abs=1e-6)


# The behaviour tests use more elements per cube than the maths tests: with very few, the
# best-of-all-shifts match alone makes an unseen random scene look half familiar.
SCENE = (16, 6, 6)


def test_shifted_copy_of_a_written_scene_reads_back_confidently():
    memory = VisualMemory(10, *SCENE, seed=0)
    scene = random_scene(11, SCENE)
    for _ in range(8):
        memory.write(scene)
    shifted = torch.roll(scene, shifts=(3, -2), dims=(1, 2))
    recalled, confidence = memory.read(shifted)
    assert confidence > 0.99
    assert torch.nn.functional.cosine_similarity(recalled.flatten(), shifted.flatten(), dim=0) > 0.99
    assert memory.read(random_scene(12, SCENE))[1] < 0.5  # an unseen scene is not recalled


def test_repetition_lowers_interestingness_monotonically():
    memory = VisualMemory(20, *SCENE, seed=0)
    scene = random_scene(21, SCENE)
    scores = [memory.interestingness(scene)]
    for _ in range(10):
        memory.write(scene)
        scores.append(memory.interestingness(scene))
    assert all(later <= earlier + 1e-6 for earlier, later in zip(scores, scores[1:])), scores
    assert scores[0] > 0.5
    assert scores[-1] < 0.05 * scores[0]
    assert min(scores) >= 0.0  # confidence is a cosine: never above 1


def test_no_catastrophic_forgetting_within_capacity():
    memory = VisualMemory(20, *SCENE, seed=0)
    scene_a = random_scene(31, SCENE)
    for _ in range(5):
        memory.write(scene_a)
    for k in range(8):  # fewer other writes than there are cubes
        memory.write(random_scene(400 + k, SCENE))
    remembered = memory.read(scene_a)[1]
    unseen = memory.read(random_scene(999, SCENE))[1]
    assert remembered > 0.6
    assert remembered > unseen + 0.25


@pytest.mark.parametrize("as_batch", [True, False])
def test_prefill_makes_the_prefilled_scenes_uninteresting(as_batch):
    memory = VisualMemory(16, *SCENE, seed=0)
    places = [random_scene(50 + k, SCENE) for k in range(2)]
    # a short clip of each place: noisy views, as consecutive camera frames would be
    clips = [place + 0.3 * random_scene(70 + 10 * k + j, SCENE)
             for k, place in enumerate(places) for j in range(5)]
    unseen_before = memory.interestingness(random_scene(59, SCENE))
    weights = memory.prefill(torch.stack(clips) if as_batch else iter(clips))
    assert weights.shape == (len(clips), 16)
    unseen = min(unseen_before, memory.interestingness(random_scene(59, SCENE)))
    fresh_views = [place + 0.3 * random_scene(90 + k, SCENE) for k, place in enumerate(places)]
    for frame in places + fresh_views:
        assert memory.interestingness(frame) < 0.5 * unseen


def test_prefill_writes_in_order_like_write():
    by_prefill, by_write = VisualMemory(8, C, H, W, seed=5), VisualMemory(8, C, H, W, seed=5)
    frames = torch.stack([random_scene(60 + k) for k in range(5)])
    weights = by_prefill.prefill(frames)
    expected = torch.stack([by_write.write(frame) for frame in frames])
    assert torch.equal(weights, expected)
    assert torch.equal(by_prefill.cubes, by_write.cubes)
    with pytest.raises(ValueError, match="prefill"):
        by_prefill.prefill(frames[0])  # a single (C, H, W) cube is not a batch


def test_state_dict_round_trip_through_a_file(tmp_path):
    memory = VisualMemory(12, C, H, W, gamma_w=4.0, gamma_v=6.0, seed=1)
    for k in range(5):
        memory.write(random_scene(70 + k % 2))
    path = tmp_path / "memory.pt"
    torch.save(memory.state_dict(), path)
    restored = VisualMemory(12, C, H, W, seed=99)  # other cubes and gammas until loaded
    restored.load_state_dict(torch.load(path, weights_only=True))

    assert (restored.gamma_w, restored.gamma_v, restored.eps) == (4.0, 6.0, memory.eps)
    assert torch.equal(restored.cubes, memory.cubes)
    x = torch.roll(random_scene(71), shifts=(1, 0), dims=(1, 2))
    original, loaded = memory.read_details(x), restored.read_details(x)
    assert torch.equal(original.recalled, loaded.recalled)
    assert original.confidence == loaded.confidence
    assert torch.equal(memory.write(x), restored.write(x))  # and they keep evolving identically
    assert torch.equal(memory.read(x)[0], restored.read(x)[0])

    rebuilt = VisualMemory.from_state_dict(torch.load(path, weights_only=True))
    assert torch.equal(rebuilt.read(x)[0], VisualMemory.from_state_dict(torch.load(path)).read(x)[0])


def test_state_dict_is_a_snapshot():
    memory = VisualMemory(6, C, H, W, seed=1)
    state = memory.state_dict()
    saved_cubes, saved_spectra = state["cubes"].clone(), state["spectra"].clone()
    memory.write(random_scene(1))
    assert torch.equal(state["cubes"], saved_cubes) and torch.equal(state["spectra"], saved_spectra)
    restored = VisualMemory(6, C, H, W, seed=2)
    restored.load_state_dict(state)
    restored.write(random_scene(2))
    assert torch.equal(state["spectra"], saved_spectra)


def test_state_with_only_cubes_loads():
    memory = VisualMemory(6, C, H, W, seed=1)
    memory.write(random_scene(1))
    restored = VisualMemory(6, C, H, W, seed=3)
    restored.load_state_dict({"shape": (6, C, H, W), "cubes": memory.cubes})
    x = random_scene(2)
    assert restored.read(x)[1] == pytest.approx(memory.read(x)[1], abs=1e-5)


def test_load_rejects_mismatched_or_malformed_state():
    state = VisualMemory(6, C, H, W, seed=1).state_dict()
    other = VisualMemory(7, C, H, W, seed=1)
    before = other.cubes
    with pytest.raises(ValueError, match=r"shape.*\(6, 6, 5, 6\).*\(7, 6, 5, 6\)"):
        other.load_state_dict(state)
    with pytest.raises(ValueError, match="shape"):
        VisualMemory(6, C, H, W + 1).load_state_dict(state)
    broken = dict(state, spectra=state["spectra"][:, :, :, :2])
    with pytest.raises(ValueError, match="spectra"):
        VisualMemory(6, C, H, W).load_state_dict(broken)
    with pytest.raises(ValueError, match="shape"):
        VisualMemory(6, C, H, W).load_state_dict({"cubes": state["cubes"]})
    assert torch.equal(other.cubes, before)  # a rejected load changes nothing


def test_frame_identical_to_a_cube_gives_finite_weights():
    for eps in (1e-4, 1e-7):
        memory = exact_memory(8, seed=0, eps=eps)
        cube = memory.cubes[3].clone()
        for x in (cube, -cube):  # cosine +1 and -1: tan would be infinite without the clamp
            weights = memory.read_details(x).weights
            assert torch.isfinite(weights).all() and weights.sum() == pytest.approx(1.0, abs=1e-5)
        write_weights = memory.write(cube)
        assert torch.isfinite(write_weights).all()
        assert int(write_weights.argmax()) == 3 and write_weights[3] > 0.99
        recalled, confidence = memory.read(cube)
        assert torch.isfinite(recalled).all() and math.isfinite(confidence) and confidence > 0.99


def test_attention_weights_clamp_at_both_ends():
    weights = attention_weights(torch.tensor([1.0, -1.0, 0.0, 1.5]), gamma=5.0, eps=1e-4)
    assert torch.isfinite(weights).all()
    assert weights[0] == pytest.approx(0.5) and weights[3] == pytest.approx(0.5)


def test_shift_phase_ramps_shift_spectra_like_roll():
    cube = random_scene(5)
    shifts = torch.tensor([[2, 5], [4, 1]])
    ramps = shift_phase_ramps(shifts, H, W)  # (F, 2)
    spectrum = torch.fft.rfft2(cube)  # (C, H, W//2+1)
    for i, (dh, dw) in enumerate(shifts.tolist()):
        ramp = ramps[:, i].reshape(H, W // 2 + 1)
        shifted = torch.fft.irfft2(spectrum * ramp, s=(H, W))
        torch.testing.assert_close(shifted, torch.roll(cube, shifts=(dh, dw), dims=(1, 2)),
                                   atol=1e-5, rtol=0)


@pytest.mark.parametrize("bad, message", [
    (torch.zeros(C, H), "shape"),
    (torch.zeros(1, C, H, W), "shape"),
    (torch.zeros(C, W, H), "shape"),
    (torch.full((C, H, W), float("nan")), "NaN"),
    (torch.zeros(C, H, W).index_fill_(0, torch.tensor([1]), float("inf")), "NaN or infinite"),
    (torch.zeros(C, H, W, dtype=torch.int64), "floating"),
    (torch.zeros(C, H, W, dtype=torch.complex64), "floating"),
    ([[0.0]], "Tensor"),
])
def test_bad_input_raises_value_error(bad, message):
    memory = VisualMemory(4, C, H, W, seed=0)
    before = memory.cubes
    for call in (memory.write, memory.read, memory.interestingness):
        with pytest.raises(ValueError, match=message):
            call(bad)
    assert torch.equal(memory.cubes, before)


def test_other_float_dtypes_and_numpy_are_accepted_as_float32():
    memory = VisualMemory(4, C, H, W, seed=0)
    x = random_scene(1)
    reference = memory.read(x)[1]
    assert memory.read(x.double())[1] == pytest.approx(reference, abs=1e-6)
    assert memory.read(x.numpy())[1] == pytest.approx(reference, abs=1e-6)
    assert memory.read(x)[0].dtype == torch.float32


def test_construction_and_seeding():
    memory = VisualMemory(5, C, H, W, seed=3)
    assert (memory.n, len(memory), memory.shape) == (5, 5, (C, H, W))
    assert memory.cubes.shape == (5, C, H, W) and memory.cubes.dtype == torch.float32
    assert torch.equal(memory.cubes, VisualMemory(5, C, H, W, seed=3).cubes)
    assert not torch.equal(memory.cubes, VisualMemory(5, C, H, W, seed=4).cubes)
    assert memory.cubes.std() == pytest.approx(1.0, abs=0.15)  # standard normal cubes
    for bad in (dict(n=0), dict(c=-1), dict(h=2.5), dict(gamma_w=float("inf")), dict(eps=0.0)):
        kwargs = dict(n=5, c=C, h=H, w=W) | bad
        with pytest.raises(ValueError):
            VisualMemory(**kwargs)


def test_cached_norms_stay_exact_over_many_writes():
    memory = VisualMemory(6, C, H, W, seed=0)
    memory.norm_refresh_interval = 7
    rng = np.random.default_rng(0)
    for k in range(20):
        memory.write(torch.from_numpy(rng.normal(size=(C, H, W)).astype(np.float32) * (k + 1)))
    torch.testing.assert_close(memory.norms, memory.cubes.flatten(1).norm(dim=1), atol=1e-3, rtol=1e-5)


def test_bench_memory_reports_medians_for_every_size():
    from benchmarks.memory import bench_memory

    results = bench_memory(sizes=(3, 100), c=2, h=3, w=4, repeats=2, naive_repeats=1)
    assert set(results) == {"N=3", "N=100"}
    for entry in results.values():
        assert entry["read_ms"] > 0 and entry["write_ms"] > 0 and entry["read_then_write_ms"] > 0
    assert results["N=100"]["read_speedup"] == pytest.approx(
        results["N=100"]["naive_read_ms"] / results["N=100"]["read_ms"])
    assert "naive_read_ms" not in results["N=3"]
    assert torch.get_num_threads() == 1  # restored
