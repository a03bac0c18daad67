"""``airint replay export``: write a mission replay (frames or video, COCO boxes, ground truth).

Why a file of its own: the replay flags (--dataset/--seed/--size/--boring/--interesting/
--max-images/--splits) are shared by every command that consumes a replay (camera, eval), so
they live in :func:`add_replay_arguments` / :func:`replay_from_args`; ``services/cli.py`` wires
:func:`add_arguments` and :func:`run` into the ``airint`` parser.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from shared.replay import MissionReplay, load_dataset
from services.argtypes import positive_int

PROG = "airint replay export"
_SYNTHETIC_WORDS = ("synthetic", "none")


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


def _names(values: list[str] | None) -> list[str] | None:
    """Accept both ``--boring fish shark`` and ``--boring fish,shark``."""
    if values is None:
        return None
    return [n.strip() for v in values for n in v.split(",") if n.strip()]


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


def replay_from_args(args: argparse.Namespace) -> MissionReplay:
    """Build the replay the shared flags describe.

    An explicit ``--dataset`` that does not exist is an error (``FileNotFoundError``), never a
    silent switch to the synthetic stream; only the *default* location falls back.
    """
    kw = dict(size=tuple(getattr(args, "size", None) or (320, 320)), seed=int(getattr(args, "seed", 0) or 0),
              boring_classes=_names(getattr(args, "boring", None)),
              interesting_classes=_names(getattr(args, "interesting", None)),
              max_images=getattr(args, "max_images", None))
    splits = _names(getattr(args, "splits", None))
    ds = getattr(args, "dataset", None)
    if ds is None:
        return MissionReplay.default(splits=splits, **kw)
    if str(ds).strip().lower() in _SYNTHETIC_WORDS:
        return MissionReplay(None, **kw)
    return MissionReplay(load_dataset(Path(ds), splits=splits), **kw)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags of ``airint replay export``."""
    parser.add_argument("--out", required=True, metavar="DIR",
                        help="output folder: frames/ (or mission.mp4), boxes.coco.json, interesting.txt")
    add_replay_arguments(parser)
    parser.add_argument("--video", action="store_true",
                        help="write DIR/mission.mp4 (mp4v) instead of the DIR/frames/ JPEG folder")
    parser.add_argument("--fps", type=float, default=10.0, help="video frame rate (default 10)")
    parser.add_argument("--jpeg-quality", type=int, default=90, metavar="Q",
                        help="JPEG quality of the frames folder, 1..100 (default 90)")


def run(args: argparse.Namespace) -> int:
    """Export; one summary line on stdout, or one error line on stderr and exit code 2."""
    try:
        if not 1 <= int(args.jpeg_quality) <= 100:
            raise ValueError(f"--jpeg-quality must be 1..100, got {args.jpeg_quality}")
        if not float(args.fps) > 0:
            raise ValueError(f"--fps must be > 0, got {args.fps}")
        rep = replay_from_args(args)
        out = Path(args.out)
        if out.exists() and not out.is_dir():
            raise ValueError(f"--out {out} exists and is not a folder")
        out.mkdir(parents=True, exist_ok=True)
        media = out / ("mission.mp4" if args.video else "frames")
        rep.write_frames(media, jpeg_quality=int(args.jpeg_quality), fps=float(args.fps))
        rep.write_coco(out / "boxes.coco.json")
        rep.write_ground_truth(out / "interesting.txt")
    except (FileNotFoundError, ValueError, OSError, RuntimeError) as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 2
    src = "SYNTHETIC stream (no data set found)" if rep.synthetic else f"data set {rep.dataset.root}"
    failed = f", {rep.decode_failures} unreadable source images" if rep.decode_failures else ""
    print(f"replay export: {len(rep)} frames, {len(rep.interesting_frames())} interesting, {src}, "
          f"seed {rep.seed}, {rep.size[0]}x{rep.size[1]}{failed} -> {media}, {out / 'boxes.coco.json'}, "
          f"{out / 'interesting.txt'}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Standalone entry (``python -m services.replay_cli``), same flags as ``airint replay export``."""
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
