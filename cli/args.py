"""The flags of ``airint``'s bigger commands (train-base, eval fsod/aucop/interest/mission, replay export).

Kept apart from the commands themselves so building ``airint``'s parser does not import torch or
OpenCV (every service start, and every container healthcheck, would pay ~2 s for it).
"""
from __future__ import annotations

import argparse

from cli.argtypes import non_negative_int, positive_float, positive_int

from shared.paths import DEFAULT_BASE_CLASSES, base_checkpoint


def train_base(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dataset", default=None, help="YOLO directory or COCO JSON (default: the aquarium set)")
    p.add_argument("--base", default=DEFAULT_BASE_CLASSES, help="comma-separated base classes")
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
                   help="second stage: start from this trained base model (the single neck keeps its 1x1 reduction; "
                        "--neck fpn: a pyramid model, whose input size and channels the run keeps)")
    p.add_argument("--tune-from", type=int, default=0, metavar="BLOCK",
                   help="with --init: also train the MobileNetV2 blocks from BLOCK on (14 = the last stage; --neck "
                        "fpn: up to block 17, and the crops keep ImageNet's blocks); their weights go into the "
                        "checkpoint. 0 = the ImageNet features stay frozen")
    p.add_argument("--schedule", choices=("step", "cosine"), default="step",
                   help="lr schedule: warm-up then x0.1 at 70 %% and 90 %% (step), or a short warm-up and a cosine decay")
    p.add_argument("--input-size", type=int, default=320,
                   help="square input size in pixels (--neck fpn: the short side; 448 keeps the small animals)")
    p.add_argument("--neck", choices=("single", "fpn"), default="single",
                   help="single: one stride-16 map through a 1x1 reduction (the two-stage recipe below); fpn: a "
                        "feature pyramid over the frozen strides 8/16/32, aspect kept, trained on cached maps")
    p.add_argument("--max-size", type=int, default=0,
                   help="--neck fpn: longest side in pixels (0 = 4/3 of --input-size)")
    p.add_argument("--fpn-channels", type=int, default=128, help="--neck fpn: channels of every pyramid level")
    p.add_argument("--scales", type=int, nargs="+", default=None, metavar="SHORT_SIDE",
                   help="--neck fpn: short sides the training copies are cached at (scale jitter; default --input-size)")
    p.add_argument("--color-jitter", type=float, default=0.2,
                   help="--neck fpn: brightness/contrast/saturation jitter of every cached copy but the first (0 = off)")
    p.add_argument("--semantic", type=int, default=None, metavar="SIZE",
                   help="--neck fpn: the last layer also sees each RoI's ImageNet 1280-d feature (RoIAlign SIZE x SIZE "
                        "of the frozen stride-32 map, averaged), added after training with zero weights for the "
                        "base classes; what new classes are learnt from (docs/detector.md). Default 1 with --neck fpn (as good as 3 "
                        "and cheaper on the robot: bench/detector_speed/); 0 = off")
    p.add_argument("--crop", type=int, default=0, metavar="SIZE",
                   help="with --semantic: that feature is instead each of the RPN's best --crop-top proposals cropped "
                        "from the input (--crop-context on each side), resized to SIZE x SIZE and embedded by all of "
                        "ImageNet MobileNetV2; the robot crops only while a taught class reads it (docs/detector.md, "
                        "\"Crops\"). 0 = off")
    p.add_argument("--crop-top", type=int, default=30, help="--crop: proposals a frame that are cropped (the RPN's best)")
    p.add_argument("--crop-context", type=float, default=0.1, help="--crop: context added on each side, a share of the box")
    p.add_argument("--crop-guide", type=int, default=0, metavar="N",
                   help="--crop: N of the --crop-top rows cropped are the proposals the taught classes score highest on the "
                        "box head's part, instead of the RPN's next best (docs/detector.md, \"Crops where the taught class "
                        "is\"); 0 = the RPN's best only")
    p.add_argument("--checkpoint-every", type=int, default=100,
                   help="--neck fpn: save the run's state every this many iterations (OUT.resume)")
    p.add_argument("--resume", action="store_true",
                   help="--neck fpn: continue the interrupted run saved in OUT.resume (same flags)")
    p.add_argument("--novel-capacity", type=int, default=10, help="unused slots of the last layer for novel classes (it grows beyond)")
    p.add_argument("--max-images", type=int, default=0, help="0 = all (smoke runs: a few)")
    p.add_argument("--seed", type=int, default=0, help="random seed")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--out", default="var/base-model.pt",
                   help="checkpoint to write (the committed default model is rebuilt by make base-model)")
    p.add_argument("--card", default=None, help="model card path (default: --out with the suffix .md)")
    p.add_argument("--log-file", default=None, help="also write progress lines here")
    p.add_argument("--no-eval", action="store_true", help="skip the base AP evaluation")


def eval_fsod(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dataset", default=None, help="YOLO directory or COCO JSON (default: the aquarium set)")
    p.add_argument("--checkpoint", default=str(base_checkpoint()), help="base detector checkpoint")
    p.add_argument("--base", default=DEFAULT_BASE_CLASSES, help="comma-separated base classes (in the checkpoint)")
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
    p.add_argument("--mirror-shots", action=argparse.BooleanOptionalAction, default=True,
                   help="each novel shot's boxes also embedded in the mirrored photo and averaged, as the trainer does "
                        "(trainer.mirror_shots; results before 2026-12-24 were made without: --no-mirror-shots)")
    p.add_argument("--imprint-blend", type=float, default=0.3, metavar="SHARE",
                   help="AirInteraction: each taught row scored with this share of its ImageNet part from the imprint "
                        "of its shots so far, as the trainer publishes it (trainer.imprint_blend; results before "
                        "2026-12-24 evening were made without: 0)")
    p.add_argument("--score-thresh", type=float, default=0.5,
                   help="the robot's score threshold (detector.score_thresh) for the images-hit / false-alarm columns")
    p.add_argument("--base-pool", type=int, default=0, metavar="N",
                   help="AirInteraction: its base images are an N-shot set of each base class cached before the clock "
                        "starts, as the trainer's pool (trainer.base_shots); 0 = the run's own K-shot set, charged")
    p.add_argument("--methods", default="tfa,air,imprint", help="comma-separated subset of tfa, air, imprint")
    p.add_argument("--json", default=None, help="write all results here")
    p.add_argument("--plot", default=None, help="write the AP-over-time figure (PNG) here")


def eval_aucop(parser: argparse.ArgumentParser) -> None:
    """Add the ``eval aucop`` flags to ``parser``."""
    parser.add_argument(
        "--ground-truth", dest="ground_truth", nargs="+", required=True, metavar="GT",
        help="ground-truth files, one interesting frame index a line (one file a sequence)",
    )
    parser.add_argument(
        "--scores", nargs="+", required=True, metavar="SCORES",
        help="scores files, 'frame_index score' a line; the i-th pairs with the i-th --ground-truth file",
    )
    parser.add_argument(
        "--delta", nargs="+", type=positive_float, default=_aucop_deltas(), metavar="D",
        help="accept the top floor(D*k) frames of a window holding k interesting frames "
        "(default: 1 2 4)",
    )
    parser.add_argument(
        "--tol", type=non_negative_int, default=1, metavar="FRAMES",
        help="a hit within this many frames of the interesting frame counts (default: 1)",
    )
    parser.add_argument(
        "--min-object", dest="min_object", type=non_negative_int, default=1, metavar="K",
        help="accept at least the top K frames of every window (default: 1)",
    )
    parser.add_argument(
        "--resolution", type=positive_int, default=100, metavar="R",
        help="number of window lengths, i*L/R for i = 1..R (default: 100)",
    )
    parser.add_argument(
        "--json", action="store_true",
        help="print the result as JSON ({'aucop': ..., 'curves': ..., 'sequences': [...]}) instead of a table",
    )
    parser.add_argument(
        "--plot", metavar="FILE", default=None,
        help="also write the mean online-precision curves, one line per delta, as a PNG to FILE",
    )


def eval_interest(p: argparse.ArgumentParser) -> None:
    p.add_argument("--stream", default="replay",
                   help="replay (default) | video file | image folder | camera index | URL")
    p.add_argument("--out", required=True, help="scores file to write (`frame_index score` a line)")
    p.add_argument("--ground-truth", help="interesting frames (one index a line); the replay writes its own next to --out")
    p.add_argument("--max-frames", type=int, default=0, help="stop after this many frames (0 = the whole stream)")
    p.add_argument("--memory-size", dest="memory.size", type=int, help="memory cubes N")
    p.add_argument("--smoothing", dest="filter.smoothing", type=int, help="moving-average window")
    p.add_argument("--target-ratio", dest="filter.target_ratio", type=float, help="adaptive selection send ratio")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")


def eval_mission(p: argparse.ArgumentParser) -> None:
    from eval.mission.runner import PROFILES, QUICK  # plain dicts: no heavy imports

    p.add_argument("--out", default="mission-results", help="results directory (tables, plots, summary.md, runs/)")
    p.add_argument("--quick", action="store_true",
                   help=f"a short mission: {QUICK['max_images']} source images, {QUICK['fps']:g} fps, "
                        f"{QUICK['passes']} passes, {QUICK['operator_delay']:g} s operator delay")
    p.add_argument("--dataset", help="detection data set of the replay (default ../shared/data/aquarium)")
    p.add_argument("--max-images", type=int, help="source images of the replay stream (default 60; 0 = all)")
    p.add_argument("--passes", type=int, help="times the camera plays the stream (default 2: the second revisits)")
    p.add_argument("--fps", type=float, help="camera rate in frames/s (default 5)")
    p.add_argument("--link", nargs="+", default=["clean"], choices=list(PROFILES),
                   help="link profiles, one run each: clean | lossy (5%% loss, 60±20 ms, 2 Mbit/s) | "
                        "outages (6 s down every 26 s) | none (one router, no emulator)")
    p.add_argument("--k", nargs="+", type=int, default=[1, 2, 3], help="operator's boxes per class (one run each)")
    p.add_argument("--seeds", nargs="+", type=int, default=[0], help="seeds of stream, memory and link (one run each)")
    p.add_argument("--ratio", type=float, help="trainer's mixture ratio r (config trainer.ratio)")
    p.add_argument("--operator-delay", type=float, help="seconds the simulated operator looks at a scene (default 2)")
    p.add_argument("--target-ratio", type=float, help="filter's adaptive send ratio (config filter.target_ratio)")
    p.add_argument("--eval-images", type=int, help="held-out images for the detector's AP (default 100)")
    p.add_argument("--no-detector", action="store_true", help="memory only: no detector and no trainer")
    p.add_argument("--startup-timeout", type=float, default=240.0, help="seconds for all services to come up")
    p.add_argument("--drain-timeout", type=float, default=90.0,
                   help="seconds after the camera for the outbox to drain and the operator to empty the queue")


def _size(text: str) -> tuple[int, int]:
    """``320x320``, ``640X480``, ``640,480`` or ``320`` (square)."""
    t = text.strip().lower().replace("*", "x").replace(",", "x")
    try:
        parts = [int(p) for p in t.split("x")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"invalid size {text!r} (expected WxH, e.g. 320x320)") from None
    if len(parts) == 1:
        parts *= 2
    if len(parts) != 2 or min(parts) < 8 or max(parts) > 8192:
        raise argparse.ArgumentTypeError(f"invalid size {text!r} (expected WxH, each 8..8192)")
    return parts[0], parts[1]


def add_replay_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags that choose and shape a mission replay (shared by export, camera, eval)."""
    g = parser.add_argument_group("mission replay")
    g.add_argument("--dataset", metavar="PATH", default=None,
                   help="YOLO data set directory (with data.yaml) or COCO .json; default: the aquarium set "
                        "(shared.paths.aquarium_dir(), env AIRINT_DATASET) if present, else the synthetic "
                        "stream; 'synthetic' forces the synthetic stream")
    g.add_argument("--seed", type=int, default=0,
                   help="random seed: same seed and data give byte-identical frames and ground truth (default 0)")
    g.add_argument("--size", type=_size, default=(320, 320), metavar="WxH",
                   help="output frame size in pixels (default 320x320)")
    g.add_argument("--boring", nargs="+", metavar="CLASS", default=None,
                   help="uninteresting classes that fill the long stretches (default: fish); "
                        "space- or comma-separated")
    g.add_argument("--interesting", nargs="+", metavar="CLASS", default=None,
                   help="classes whose visible boxes make a frame interesting (default: every class not boring)")
    g.add_argument("--max-images", type=positive_int, default=None, metavar="N",
                   help="use at most N source images (short demos/tests; default: all the ordering uses)")
    g.add_argument("--splits", nargs="+", metavar="SPLIT", default=None,
                   help="YOLO splits to use, in order (default: all of train valid test that exist)")


def replay_export(parser: argparse.ArgumentParser) -> None:
    """Flags of ``airint replay export``."""
    parser.add_argument("--out", required=True, metavar="DIR",
                        help="output folder: frames/ (or mission.mp4), boxes.coco.json, interesting.txt")
    add_replay_arguments(parser)
    parser.add_argument("--video", action="store_true",
                        help="write DIR/mission.mp4 (mp4v) instead of the DIR/frames/ JPEG folder")
    parser.add_argument("--fps", type=float, default=10.0, help="video frame rate (default 10)")
    parser.add_argument("--jpeg-quality", type=int, default=90, metavar="Q",
                        help="JPEG quality of the frames folder, 1..100 (default 90)")


def _aucop_deltas() -> list[float]:
    from eval.aucop import DEFAULT_DELTAS

    return list(DEFAULT_DELTAS)
