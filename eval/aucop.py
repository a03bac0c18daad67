"""AUC-OP: the area under the online-precision curve (Wang et al., ECCV 2020,
"Visual Memorability for Robotic Interestingness via Unsupervised Online Learning").

A robot scores every frame of a sequence as it arrives; humans marked some frames
interesting.  Online precision asks, for each interesting frame ``g``: looking back over
the last ``N`` frames (the robot's "recent memory"), would ``g`` (give or take ``tol``
frames) have been among the ``K`` highest-scoring frames, where ``K`` is ``delta`` times
the number of interesting frames in that window?

Definition, for scores ``s[0..L-1]`` and ground-truth frames ``G`` (unique indices):

* window lengths ``N_i = floor(i * L / R)`` for ``i = 1..R`` (``R`` = ``resolution``);
* for ``g`` in ``G`` the window is frames ``max(0, g - N_i + 1) .. g`` (inclusive);
* ``K = max(min_object, floor(delta * |G ∩ window|))``;
* ``g`` is *detected* if the window holds fewer than ``K`` frames, or if any frame within
  ``±tol`` of ``g`` (clipped to ``[0, L-1]``; it may lie after ``g``) scores at least the
  ``K``-th highest score in the window (ties count as detected; ``K <= 0`` is detected);
* curve point ``i`` is the detected fraction of ``G``; point 0 is 1 by definition;
* ``AUC-OP(delta)`` is the mean of the ``R + 1`` points.  A data set's figure is the mean
  over its sequences.

This matches the reference evaluation of the SubT tools (github.com/wang-chen/SubT),
except that duplicate ground-truth indices are counted once here.

Implementation: "``m_g`` >= K-th highest score of the window" is equivalent to "fewer than
``K`` window frames score strictly above ``m_g``" (``m_g`` = the best score within ``±tol``
of ``g``), and that count also settles the "window shorter than K" rule.  Per ground-truth
frame one prefix sum over ``s > m_g`` gives the count for every window length at once, so
a sequence costs ``O(|G| * L)`` whatever ``R`` and the number of deltas.

Pure maths and file parsing; no CLI (see ``eval/aucop_report.py``).
"""
from __future__ import annotations

import math
import re
import warnings
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

__all__ = [
    "MissingFramesWarning",
    "online_precision_curves",
    "online_precision_curve",
    "aucop",
    "load_ground_truth",
    "load_scores",
    "evaluate_dataset",
    "delta_key",
]

DEFAULT_DELTAS = (1.0, 2.0, 4.0)

#: Refuse to build a dense score array longer than this (a typo'd frame index would
#: otherwise allocate gigabytes).
MAX_FRAMES = 10_000_000

# Bound the (chunk x L) work arrays to about this many elements.
_CHUNK_ELEMENTS = 1 << 22

_INT_RE = re.compile(r"[+-]?[0-9]+")


class MissingFramesWarning(UserWarning):
    """A scores file skips some frame indices; those frames score ``-inf``."""


# --------------------------------------------------------------------------- validation


def _check_scores(scores) -> np.ndarray:
    s = np.asarray(scores, dtype=np.float64)
    if s.ndim != 1:
        raise ValueError(f"scores must be a 1-D array, got shape {s.shape}")
    if s.size == 0:
        raise ValueError("scores is empty: the sequence has no frames")
    if np.isnan(s).any():
        raise ValueError(f"scores contain NaN (first at frame {int(np.flatnonzero(np.isnan(s))[0])})")
    return s


def _check_ground_truth(gt, length: int) -> np.ndarray:
    g = np.asarray(list(gt) if not isinstance(gt, np.ndarray) else gt)
    if g.size == 0:
        raise ValueError("no ground-truth frames: AUC-OP is undefined for an empty ground truth")
    if g.ndim != 1:
        g = g.reshape(-1)
    if g.dtype.kind == "f":
        if not np.all(np.isfinite(g)) or not np.all(g == np.round(g)):
            raise ValueError("ground-truth frame indices must be integers")
    elif g.dtype.kind not in "iu":
        raise ValueError(f"ground-truth frame indices must be integers, got dtype {g.dtype}")
    g = np.unique(g.astype(np.int64))
    bad = g[(g < 0) | (g >= length)]
    if bad.size:
        raise ValueError(
            f"ground-truth frame index {int(bad[0])} is outside the sequence [0, {length - 1}] "
            f"({bad.size} such index{'es' if bad.size > 1 else ''}); "
            f"the scores cover {length} frames"
        )
    return g


def _check_params(tol, min_object, resolution) -> tuple[int, int, int]:
    def as_int(name, v):
        if isinstance(v, bool) or not float(v).is_integer():
            raise ValueError(f"{name} must be an integer, got {v!r}")
        return int(v)

    tol, min_object, resolution = as_int("tol", tol), as_int("min_object", min_object), as_int("resolution", resolution)
    if tol < 0:
        raise ValueError(f"tol must be >= 0, got {tol}")
    if min_object < 0:
        raise ValueError(f"min_object must be >= 0, got {min_object}")
    if resolution < 1:
        raise ValueError(f"resolution must be >= 1, got {resolution}")
    return tol, min_object, resolution


def _check_deltas(deltas: Iterable[float]) -> list[float]:
    out: list[float] = []
    for d in deltas:
        d = float(d)
        if not math.isfinite(d) or d <= 0:
            raise ValueError(f"delta must be a positive finite number, got {d!r}")
        if d not in out:
            out.append(d)
    if not out:
        raise ValueError("at least one delta is needed")
    return out


def delta_key(delta: float) -> str:
    """The JSON key of a delta: ``1.0 -> "1"``, ``1.5 -> "1.5"``."""
    d = float(delta)
    return str(int(d)) if d.is_integer() else repr(d)


# --------------------------------------------------------------------------- the metric


def _window_counts(s: np.ndarray, g: np.ndarray, tol: int, resolution: int) -> tuple[np.ndarray, np.ndarray]:
    """For every window length ``N_i`` (rows, i = 1..R) and ground-truth frame (columns):
    ``above`` = window frames scoring strictly more than the best score within ±tol of g,
    ``truth`` = ground-truth frames in the window."""
    length = s.size
    n = (np.arange(1, resolution + 1, dtype=np.int64) * length) // resolution  # N_i
    starts = np.maximum(0, g[None, :] - n[:, None] + 1)  # (R, |G|); g + 1 (empty) when N_i == 0

    marks = np.zeros(length + 1, dtype=np.int64)
    marks[g + 1] = 1
    before = np.cumsum(marks)  # before[k] = number of ground-truth frames < k
    truth = before[g + 1][None, :] - before[starts]

    t = min(tol, length - 1)
    offsets = np.arange(-t, t + 1, dtype=np.int64)
    above = np.empty_like(truth)
    chunk = max(1, _CHUNK_ELEMENTS // (length + 1))
    for lo in range(0, g.size, chunk):
        gc = g[lo : lo + chunk]
        best = s[np.clip(gc[:, None] + offsets[None, :], 0, length - 1)].max(axis=1)  # m_g
        prefix = np.zeros((gc.size, length + 1), dtype=np.int32)
        np.cumsum(s[None, :] > best[:, None], axis=1, out=prefix[:, 1:])
        rows = np.arange(gc.size)
        above[:, lo : lo + chunk] = prefix[rows, gc + 1][None, :] - prefix[rows[None, :], starts[:, lo : lo + chunk]]
    return above, truth


def online_precision_curves(
    scores,
    gt: Sequence[int],
    deltas: Iterable[float] = DEFAULT_DELTAS,
    tol: int = 1,
    min_object: int = 1,
    resolution: int = 100,
) -> np.ndarray:
    """Online-precision curves for several deltas at once: shape ``(len(deltas), R + 1)``.

    Row ``j`` is :func:`online_precision_curve` for ``deltas[j]`` (deltas as given; the
    window statistics are shared, so extra deltas are nearly free).
    """
    s = _check_scores(scores)
    g = _check_ground_truth(gt, s.size)
    tol, min_object, resolution = _check_params(tol, min_object, resolution)
    deltas = [float(d) for d in deltas]
    _check_deltas(deltas)
    above, truth = _window_counts(s, g, tol, resolution)
    curves = np.ones((len(deltas), resolution + 1))
    for j, delta in enumerate(deltas):
        k = np.maximum(min_object, np.floor(truth * delta).astype(np.int64))
        curves[j, 1:] = ((k <= 0) | (above < k)).mean(axis=1)
    return curves


def online_precision_curve(
    scores,
    gt: Sequence[int],
    delta: float = 1.0,
    tol: int = 1,
    min_object: int = 1,
    resolution: int = 100,
) -> np.ndarray:
    """The online-precision curve (length ``R + 1``, ``curve[0] == 1``) of one sequence.

    ``curve[i]`` is the fraction of ground-truth frames ``g`` detected with window length
    ``floor(i * L / R)``; see the module docstring for the definition.  Raises
    ``ValueError`` for empty/NaN scores, an empty ground truth, or indices outside
    ``[0, L-1]``.
    """
    return online_precision_curves(scores, gt, (delta,), tol, min_object, resolution)[0]


def aucop(
    scores,
    gt: Sequence[int],
    delta: float = 1.0,
    tol: int = 1,
    min_object: int = 1,
    resolution: int = 100,
) -> float:
    """AUC-OP of one sequence: the mean of its ``R + 1`` online-precision points."""
    return float(online_precision_curve(scores, gt, delta, tol, min_object, resolution).mean())


# --------------------------------------------------------------------------- file parsing


def _read_lines(path) -> list[str]:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not a UTF-8 text file ({exc.reason} at byte {exc.start})") from None
    return text.splitlines()


def _fields(line: str) -> list[str]:
    return line.split("#", 1)[0].split()


def load_ground_truth(path) -> list[int]:
    """Read a ground-truth file: one frame index (integer >= 0) a line.

    Blank lines and ``#`` comments are ignored; duplicates are dropped; the result is
    sorted.  A malformed line raises ``ValueError`` naming the file and line number; a
    file without any index raises ``ValueError`` too.
    """
    frames: set[int] = set()
    for number, line in enumerate(_read_lines(path), start=1):
        fields = _fields(line)
        if not fields:
            continue
        if len(fields) != 1 or not _INT_RE.fullmatch(fields[0]):
            raise ValueError(f"{path}, line {number}: expected one integer frame index, got {line.strip()!r}")
        index = int(fields[0])
        if index < 0:
            raise ValueError(f"{path}, line {number}: negative frame index {index}")
        frames.add(index)
    if not frames:
        raise ValueError(f"{path}: no ground-truth frame indices in the file")
    return sorted(frames)


def load_scores(path) -> np.ndarray:
    """Read a scores file: ``frame_index score`` a line (whitespace separated).

    Returns a dense float array of length ``max(frame_index) + 1`` indexed by frame; frames
    the file skips get ``-inf`` (never counted as interesting) and one
    :class:`MissingFramesWarning` reports how many.  Blank lines and ``#`` comments are
    ignored.  A malformed line, a negative or repeated frame index, or a non-finite score
    raises ``ValueError`` naming the file and line number.
    """
    indices: list[int] = []
    values: list[float] = []
    seen: dict[int, int] = {}
    for number, line in enumerate(_read_lines(path), start=1):
        fields = _fields(line)
        if not fields:
            continue
        if len(fields) != 2 or not _INT_RE.fullmatch(fields[0]):
            raise ValueError(f"{path}, line {number}: expected 'frame_index score', got {line.strip()!r}")
        index = int(fields[0])
        try:
            value = float(fields[1])
        except ValueError:
            raise ValueError(f"{path}, line {number}: score {fields[1]!r} is not a number") from None
        if index < 0:
            raise ValueError(f"{path}, line {number}: negative frame index {index}")
        if not math.isfinite(value):
            raise ValueError(f"{path}, line {number}: score {fields[1]!r} is not finite")
        if index in seen:
            raise ValueError(f"{path}, line {number}: frame {index} already scored on line {seen[index]}")
        seen[index] = number
        indices.append(index)
        values.append(value)
    if not indices:
        raise ValueError(f"{path}: no scores in the file")
    length = max(indices) + 1
    if length > MAX_FRAMES:
        raise ValueError(f"{path}: frame index {length - 1} is implausibly large (limit {MAX_FRAMES - 1})")
    scores = np.full(length, -np.inf)
    scores[np.asarray(indices, dtype=np.int64)] = values
    missing = length - len(indices)
    if missing:
        warnings.warn(
            f"{path}: {missing} of {length} frames have no score (indices missing from the file); "
            "they score -inf",
            MissingFramesWarning,
            stacklevel=2,
        )
    return scores


# --------------------------------------------------------------------------- data sets


def evaluate_dataset(
    pairs: Sequence[tuple],
    deltas: Iterable[float] = DEFAULT_DELTAS,
    tol: int = 1,
    min_object: int = 1,
    resolution: int = 100,
    sequence_curves: bool = False,
) -> dict:
    """AUC-OP of a data set: ``pairs`` = ``[(ground_truth_path, scores_path), ...]``, one a sequence.

    Returns a JSON-ready dict::

        {"parameters": {"deltas": [1.0, 2.0, 4.0], "tol": 1, "min_object": 1, "resolution": 100},
         "aucop":  {"1": mean, "2": mean, "4": mean},          # mean over sequences
         "curves": {"1": [R + 1 points], ...},                # mean curve over sequences
         "sequences": [{"ground_truth": str, "scores": str, "frames": L, "interesting": |G|,
                        "missing_frames": n, "aucop": {"1": ..., ...},
                        "curves": {...}}, ...]}              # per-sequence curves only if asked

    Keys of ``aucop``/``curves`` are :func:`delta_key` of each delta.  Raises ``ValueError``
    (naming the files) for malformed input, ``OSError`` for unreadable files.
    """
    deltas = _check_deltas(deltas)
    tol, min_object, resolution = _check_params(tol, min_object, resolution)
    pairs = list(pairs)
    if not pairs:
        raise ValueError("no sequences to evaluate")
    keys = [delta_key(d) for d in deltas]
    sequences = []
    total = np.zeros((len(deltas), resolution + 1))
    for pair in pairs:
        if len(pair) != 2:
            raise ValueError(f"expected (ground_truth, scores) pairs, got {pair!r}")
        gt_path, scores_path = pair
        gt = load_ground_truth(gt_path)
        scores = load_scores(scores_path)
        try:
            curves = online_precision_curves(scores, gt, deltas, tol, min_object, resolution)
        except ValueError as exc:
            raise ValueError(f"{gt_path} with {scores_path}: {exc}") from None
        total += curves
        entry = {
            "ground_truth": str(gt_path),
            "scores": str(scores_path),
            "frames": int(scores.size),
            "interesting": len(gt),
            "missing_frames": int(np.isneginf(scores).sum()),
            "aucop": {k: float(c.mean()) for k, c in zip(keys, curves)},
        }
        if sequence_curves:
            entry["curves"] = {k: c.tolist() for k, c in zip(keys, curves)}
        sequences.append(entry)
    mean = total / len(pairs)
    return {
        "parameters": {"deltas": deltas, "tol": tol, "min_object": min_object, "resolution": resolution},
        "aucop": {k: float(c.mean()) for k, c in zip(keys, mean)},
        "curves": {k: c.tolist() for k, c in zip(keys, mean)},
        "sequences": sequences,
    }
