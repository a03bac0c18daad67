"""The detector's subcommands, hooked into ``airint`` by :func:`register` and :func:`dispatch`.

``airint train-base``, ``airint eval fsod``, ``airint base trainer``, ``airint robot detector``.
"""
from __future__ import annotations

from services.cli import _bus_flags


def register(sub, ev, robot, base=None):
    """Add the detector's subcommands to the parsers of ``airint``; returns the ``base`` group."""
    from services.detector_args import add_fsod_arguments, add_train_base_arguments

    p = sub.add_parser("train-base", help="train the base detector (Faster R-CNN, MobileNetV2) on the base classes",
                       description="TFA stage 1: train the base detector on a data set's base classes "
                                   "(boxes of other classes removed, their images kept).")
    add_train_base_arguments(p)
    p = ev.add_parser("fsod", help="few-shot detection: TFA vs AirInteraction vs imprint-only, COCO AP",
                      description="Novel-class AP (pycocotools) of TFA, AirInteraction r=... and imprinting, "
                                  "over seeds, with AP at wall-clock checkpoints.")
    add_fsod_arguments(p)
    p = robot.add_parser("detector", help="the onboard few-shot detector (follows the trainer's head)",
                         description="Detect on the latest frame with the base model + the latest head; publish detections.")
    _bus_flags(p)
    p.add_argument("--checkpoint", dest="detector.checkpoint", help="base checkpoint (config detector.checkpoint)")
    p.add_argument("--score-thresh", dest="detector.score_thresh", type=float, help="publish boxes at or above this")
    p.add_argument("--proposals", dest="detector.proposals", type=int,
                   help="RPN proposals per frame (config detector.proposals; 0 = the checkpoint's)")
    if base is None:
        base = sub.add_parser("base", help="base-station services").add_subparsers(
            dest="base_command", metavar="SERVICE", required=True)
    p = base.add_parser("trainer", help="fine-tune the last layer on the operator's boxes; publish heads",
                        description="Imprint new classes at once, fine-tune on cached features, publish the head.")
    _bus_flags(p, robot=False)
    p.add_argument("--checkpoint", dest="trainer.checkpoint", help="base checkpoint (config trainer.checkpoint)")
    p.add_argument("--ratio", dest="trainer.ratio", type=float, help="novel images drawn r times as often as base")
    p.add_argument("--image-root", dest="trainer.image_root", help="where annotation image paths are relative to")
    return base


def dispatch(args, cfg) -> int | None:
    """Run the command if it is one of ours; None otherwise."""
    cmd = args.command
    if cmd == "train-base":
        from services import train_base
        train_base.train(args)
        return 0
    if cmd == "eval" and getattr(args, "eval_command", None) == "fsod":
        from services import eval_fsod
        print(eval_fsod.run(args)["table"])
        return 0
    if cmd == "robot" and getattr(args, "robot_command", None) == "detector":
        from services.robot import detector
        return detector.main(cfg)
    if cmd == "base" and getattr(args, "base_command", None) == "trainer":
        from services.base import trainer
        return trainer.main(cfg)
    return None
