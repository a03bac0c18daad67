"""Command-line flags of ``airint train-base`` and ``airint eval fsod``.

Kept apart from the commands themselves so building ``airint``'s parser does not import torch
(every service start, and every container healthcheck, would pay ~2 s for it).
"""
from __future__ import annotations

import argparse

from shared.paths import REPO_ROOT

DEFAULT_BASE = "fish,jellyfish,penguin,shark"


def add_train_base_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dataset", default=None, help="YOLO directory or COCO JSON (default: the aquarium set)")
    p.add_argument("--base", default=DEFAULT_BASE, help="comma-separated base classes")
    p.add_argument("--train-splits", default="train", help="splits to train on, comma-separated")
    p.add_argument("--other-images", choices=("background", "drop"), default="background",
                   help="training photos showing a class that is not a base class: keep them with those boxes "
                        "removed (background: the heads learn such objects as background), or leave them out (drop)")
    p.add_argument("--eval-splits", default="valid,test", help="splits to evaluate base AP on, comma-separated")
    p.add_argument("--iters", type=int, default=3000, help="training iterations")
    p.add_argument("--batch", type=int, default=8, help="images per minibatch")
    p.add_argument("--lr", type=float, default=1e-3, help="peak learning rate")
    p.add_argument("--optimizer", choices=("adamw", "sgd"), default="adamw", help="adamw, or sgd with momentum 0.9")
    p.add_argument("--reduce", choices=("pca", "learned"), default="pca",
                   help="the 1x1 reduction: a fixed whitened PCA of the ImageNet features, or learned")
    p.add_argument("--joint", action="store_true",
                   help="--reduce learned: also backpropagate the box head's loss into it (about 2.7x slower on CPU)")
    p.add_argument("--init", default=None, metavar="CKPT",
                   help="second stage: start from this trained base model (its reduction stays fixed)")
    p.add_argument("--tune-from", type=int, default=0, metavar="BLOCK",
                   help="with --init: also train the MobileNetV2 blocks from BLOCK on (14 = the last stage); "
                        "their weights go into the checkpoint. 0 = the ImageNet features stay frozen")
    p.add_argument("--schedule", choices=("step", "cosine"), default="step",
                   help="lr schedule: warm-up then x0.1 at 70 %% and 90 %% (step), or a short warm-up and a cosine decay")
    p.add_argument("--input-size", type=int, default=320, help="square input size in pixels")
    p.add_argument("--novel-capacity", type=int, default=10, help="unused slots of the last layer for novel classes (it grows beyond)")
    p.add_argument("--max-images", type=int, default=0, help="0 = all (smoke runs: a few)")
    p.add_argument("--seed", type=int, default=0, help="random seed")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--out", default=str(REPO_ROOT / "models" / "base" / "aquarium-mnv2.pt"), help="checkpoint to write")
    p.add_argument("--card", default=None, help="model card path (default: MODEL_CARD.md beside --out)")
    p.add_argument("--log-file", default=None, help="also write progress lines here")
    p.add_argument("--no-eval", action="store_true", help="skip the base AP evaluation")


def add_fsod_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dataset", default=None, help="YOLO directory or COCO JSON (default: the aquarium set)")
    p.add_argument("--checkpoint", default=str(REPO_ROOT / "models" / "base" / "aquarium-mnv2.pt"), help="base detector checkpoint")
    p.add_argument("--base", default="fish,jellyfish,penguin,shark", help="comma-separated base classes (in the checkpoint)")
    p.add_argument("--novel", default="puffin,starfish,stingray", help="comma-separated novel classes")
    p.add_argument("--shots", type=int, nargs="+", default=[1, 2, 3], help="K values: instances per novel class")
    p.add_argument("--ratio", type=float, nargs="+", default=[1, 2, 3], help="AirInteraction mixture ratios r (novel images r times as often)")
    p.add_argument("--seeds", type=int, default=5, help="number of random K-shot draws")
    p.add_argument("--first-seed", type=int, default=0, help="seeds are first-seed .. first-seed+seeds-1 (split a long run)")
    p.add_argument("--clock", choices=["cpu", "wall"], default="cpu",
                   help="budget clock: this thread's CPU time (needs --threads 1; equals wall time on an idle core, "
                        "and stays fair on a shared machine) or wall time")
    p.add_argument("--resume", action="store_true",
                   help="keep the runs already in --json (or its .partial) made with the same settings; run the rest")
    p.add_argument("--merge", nargs="+", default=None, metavar="JSON",
                   help="no runs: combine the runs of these result files (same settings) into --json / --plot")
    p.add_argument("--budget", type=float, default=300.0, help="seconds of fine-tuning per run, on --clock")
    p.add_argument("--checkpoints", type=float, nargs="+", default=None,
                   help="seconds at which AP is measured (default 5 10 20 30 60 120 300, up to the budget)")
    p.add_argument("--arrival", type=float, default=3.0, help="AirInteraction: seconds between arriving shots")
    p.add_argument("--train-splits", default="train", help="splits the shots are drawn from")
    p.add_argument("--eval-splits", default="valid,test", help="splits AP is measured on")
    p.add_argument("--max-eval-images", type=int, default=0, help="0 = all (quick runs: fewer)")
    p.add_argument("--lr", type=float, default=0.01, help="SGD learning rate of the last layer")
    p.add_argument("--batch", type=int, default=4, help="images per minibatch")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--imprint", choices=["centred", "plain"], default="centred",
                   help="imprinted weights: mean box feature minus the shot image's mean background feature, or the plain mean")
    p.add_argument("--fixed", choices=["base", "none"], default="base",
                   help="rows of the last layer fine-tuning leaves as they are: background + base classes, or none (TFA's protocol)")
    p.add_argument("--regression", choices=["base-mean", "train"], default="base-mean",
                   help="AirInteraction and imprint: a new class's box regression stays the base classes' mean, or is "
                        "fine-tuned on its shots (the TFA baseline always fine-tunes it, as in the paper)")
    p.add_argument("--score-thresh", type=float, default=0.5,
                   help="the robot's score threshold (detector.score_thresh) for the images-hit / false-alarm columns")
    p.add_argument("--methods", default="tfa,air,imprint", help="comma-separated subset of tfa, air, imprint")
    p.add_argument("--json", default=None, help="write all results here")
    p.add_argument("--plot", default=None, help="write the AP-over-time figure (PNG) here")
