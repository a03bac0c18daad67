"""Where things live on disk: the repository, the model cache, the shared data sets.

Every path can be overridden by an environment variable so a user elsewhere (no
``../shared`` beside the checkout) can point the system at their own copies.
"""
from __future__ import annotations

import os
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent

# The default data set's base classes: the committed checkpoint's, ``train-base --base``'s and ``eval fsod
# --base``'s default (the Makefile's recipe trains on them).
DEFAULT_BASE_CLASSES = "fish,jellyfish,penguin,shark"


def cache_dir() -> Path:
    """Model cache (ImageNet backbone weights). ``AIRINT_CACHE`` overrides."""
    return Path(os.environ.get("AIRINT_CACHE", REPO_ROOT / ".cache" / "airint"))


def shared_data_dir() -> Path:
    """The read-only test/bench data beside the checkout. ``AIRINT_SHARED_DATA`` overrides."""
    return Path(os.environ.get("AIRINT_SHARED_DATA", REPO_ROOT.parent / "shared" / "data"))


def aquarium_dir() -> Path:
    """Default detection data set for the mission replay (may not exist)."""
    return Path(os.environ.get("AIRINT_DATASET", shared_data_dir() / "aquarium"))


def subt_dir() -> Path:
    """SubT ground truth and reference scores (may not exist)."""
    return Path(os.environ.get("AIRINT_SUBT", shared_data_dir() / "subt"))


def base_checkpoint(configured: str | os.PathLike = "") -> Path:
    """The base detector: ``configured`` (config ``detector.checkpoint`` / ``trainer.checkpoint``, a flag)
    or, when that is empty, the one committed in ``models/base/``. The one place that default lives."""
    return Path(configured) if str(configured) else REPO_ROOT / "models" / "base" / "aquarium-mnv2-fpn.pt"
