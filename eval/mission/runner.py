"""``airint eval mission``: the paper's experiment section in one command, on the real processes.

For every combination of link profile x k x seed, one *run*:

1. a fresh state directory and config file (free loopback ports) under ``--out``;
2. the real services as child processes: the base router and the link emulator (``airint link
   relay``; or one ``airint router`` with ``--link none``), ``base inbox``, ``ui``,
   ``base trainer``, and the robot services as zenoh peers through the link, ``robot filter``,
   ``robot detector``, ``robot camera`` (trainer and detector only if the base
   checkpoint exists), each logging to ``logs/NAME.log``, run by ``airint run``'s
   :class:`~services.launcher.Supervisor`; bounded waits for each to come up;
3. a *monitor* (in this process: a robot peer that does not go through the link, and a client of
   the base router for the heads) records every camera frame (seq, JPEG bytes), every score the
   filter publishes, every detection, the robot's status counters and every head the trainer sends;
4. a *simulated operator* (``eval/mission/operator.py``) judges the UI's queue over REST from the
   replay's ground truth (N / I with at most k boxes per class) after a human-like delay;
5. the camera plays the replay ``--passes`` times (the second pass revisits every scene: there the
   memory alone has learnt them, the detector knows the operator's classes), then the outbox
   drains and the operator empties the queue (bounded), and every process is stopped — always, in
   ``finally``: SIGINT, then SIGTERM and SIGKILL.

Per-frame scores come from the live filter itself (its ``FrameScore`` messages on
``{prefix}/{robot}/score``, recorded on the robot so they never cross the link), so AUC-OP
measures what the robot really computed, with the operator's feedback and the heads as they
arrived. After the runs the held-out AP of every head
version is computed offline (the recorded heads applied to the base checkpoint, pycocotools on
valid/test images the mission did not show). ``eval/mission/report.py`` writes the tables,
plots and ``summary.md``.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import os
import random
import signal
import sys
import threading
import time
import urllib.request
from pathlib import Path
from typing import TYPE_CHECKING

from shared.paths import REPO_ROOT, aquarium_dir, base_checkpoint

if TYPE_CHECKING:  # the parser imports this module for its options: zenoh and torch only when it runs
    from services.launcher import Supervisor

log = logging.getLogger("eval_mission")

#: Link profiles: settings applied through the emulator's control API once the link is up.
PROFILES = {
    "clean": {},
    "lossy": {"set": {"loss_pct": 5.0, "delay_ms": 60.0, "jitter_ms": 20.0, "rate_kbit": 2000.0}},
    "outages": {"schedule": {"flap": {"at": 15.0, "down_s": 6.0, "up_s": 20.0, "count": 40}}},
    "none": {},  # no emulator: every service on one router
}
QUICK = {"max_images": 30, "fps": 6.0, "passes": 2, "operator_delay": 1.0, "eval_images": 30}


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _toml(v) -> str:
    return json.dumps(v) if not isinstance(v, bool) else ("true" if v else "false")


def write_config(path: Path, sections: dict[str, dict]) -> Path:
    path.write_text("".join(f"[{s}]\n" + "".join(f"{k} = {_toml(v)}\n" for k, v in kv.items()) + "\n"
                            for s, kv in sections.items()))
    return path


def _jsonable(o):
    """``json.dumps`` default for a record: messages as their fields, numpy numbers as floats."""
    return dataclasses.asdict(o) if dataclasses.is_dataclass(o) else float(o)


# ---------------------------------------------------------------------------------------------
# The monitor: what the robot side sees, recorded from a robot peer that does not use the link
# ---------------------------------------------------------------------------------------------
class Monitor:
    def __init__(self, cfg, robot_conf, base_endpoint: str, robot: str):
        """``robot_conf``: a session on the robot side that adds nothing to the link (a robot peer
        that does not go through it, or the one router); heads and the trainer's status are watched
        where they are published, on ``base_endpoint``: a subscriber for them on the robot side
        would make the base send them once more across the link."""
        import zenoh

        from shared.wire.bus import Mailbox, open_session
        from shared.wire.protocol import Keys

        self.keys, self.robot = Keys(cfg.bus.prefix), robot
        self.frames: dict[int, tuple[float, int]] = {}  # seq -> (time, jpeg bytes)
        self.scores: list = []                           # the filter's FrameScore messages
        self.detections: list = []                       # the detector's Detections messages
        self.status: dict[str, dict] = {}                # service -> {"stamp", "counters", "seen"}
        self.trainer: dict | None = None
        self.heads: list[tuple[float, bytes]] = []       # (time seen at the base, HeadUpdate payload)
        # (kind, (time received, payload)); bounded: a full one refuses and counts (``overflowed``)
        self.inbox = Mailbox(10_000)
        self.sessions = [zenoh.open(robot_conf), open_session(cfg.zenoh, connect=[base_endpoint])]
        k = self.keys
        watch = ((0, "frame", k.frame(robot)), (0, "score", k.score(robot)), (0, "det", k.detections(robot)),
                 (0, "status", k.status(robot)), (1, "head", k.head()), (1, "trainer", k.trainer_status()))
        self.subs = [self.sessions[i].declare_subscriber(key, self._on(kind)) for i, kind, key in watch]

    def _on(self, kind: str):
        def cb(sample) -> None:  # copy and return (decoding happens in poll())
            self.inbox.offer(kind, (time.time(), sample.payload.to_bytes()))
        return cb

    def poll(self) -> None:
        from shared.wire.protocol import Detections, Frame, FrameScore, ProtocolError, Status, TrainerStatus, decode

        for kind, (t, payload) in self.inbox.drain():
            try:
                if kind == "frame":
                    f = decode(Frame, payload)
                    self.frames.setdefault(f.seq, (t, len(f.jpeg)))
                elif kind == "score":
                    self.scores.append(decode(FrameScore, payload))
                elif kind == "det":
                    self.detections.append(decode(Detections, payload))
                elif kind == "status":
                    s = decode(Status, payload)
                    self.status[s.service] = {"stamp": s.stamp, "counters": dict(s.counters), "seen": t}
                elif kind == "trainer":
                    self.trainer = decode(TrainerStatus, payload).__dict__
                elif kind == "head":
                    self.heads.append((t, payload))
            except ProtocolError as e:
                log.warning("monitor: bad %s message: %s", kind, e)

    def max_frame(self) -> int:
        return max(self.frames, default=-1)

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        for s in self.sessions:
            s.close()


class LinkTap:
    """Payload bytes and messages per key expression that crossed the link, counted on the base
    router by a zenoh client subscribed to ``Keys.crossing``: robot -> base where they arrive, base
    -> robot where they leave. Each expression is one a service on the far side subscribes to anyway,
    so the tap adds no traffic to the link; and each base -> robot expression has one subscriber on
    the robot (acks and verdicts the filter, heads and the trainer's status the detector), so a put
    the base makes for the robot crosses the link once. (A tap on the robot side would have to be a
    robot peer's client, and that peer would then subscribe, through the link, to what it does not
    use.) The callbacks only add two integers."""

    def __init__(self, cfg, base_endpoint: str, robot: str):
        from shared.wire.bus import open_session
        from shared.wire.protocol import Keys

        self.lock = threading.Lock()
        self.counts: dict[str, list] = {}            # name -> [direction, key, messages, bytes]
        session = open_session(cfg.zenoh, connect=[base_endpoint])
        self.sessions, self.subs = [session], []
        for name, (direction, key) in Keys(cfg.bus.prefix).crossing(robot).items():
            self.counts[name] = [direction, key, 0, 0]
            self.subs.append(session.declare_subscriber(key, self._on(name)))

    def _on(self, name: str):
        def cb(sample) -> None:
            n = len(sample.payload)
            with self.lock:
                row = self.counts[name]
                row[2] += 1
                row[3] += n
        return cb

    def snapshot(self) -> dict[str, dict]:
        with self.lock:
            return {name: {"direction": d, "key": k, "messages": m, "bytes": b}
                    for name, (d, k, m, b) in self.counts.items()}

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        for s in self.sessions:
            s.close()


def _http_json(url: str, timeout: float = 2.0):
    with urllib.request.urlopen(url, timeout=timeout) as r:
        return json.loads(r.read())


def _wait(pred, timeout: float, procs: Supervisor, what: str, period: float = 0.25) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return
        dead = procs.dead()
        if dead:
            name, code = dead[0]
            raise RuntimeError(f"{name} exited with code {code} while waiting for {what}:\n{procs.tail(name)}")
        time.sleep(period)
    raise TimeoutError(f"timed out after {timeout:.0f} s waiting for {what}")


# ---------------------------------------------------------------------------------------------
# One run
# ---------------------------------------------------------------------------------------------
def run_once(name: str, run_dir: Path, opts: dict, base_cfg) -> dict:
    """Run one mission with the real processes; returns its record (see eval/mission/report.py)."""
    import shutil

    from shared.data.replay import replay_from_config
    from eval.mission.operator import OperatorSim, UiClient, replay_truth
    from services.launcher import Supervisor, cli_command
    from shared.config import load_config

    if run_dir.exists():
        shutil.rmtree(run_dir)
    run_dir.mkdir(parents=True)
    state, base_dir = (run_dir / "state").resolve(), (run_dir / "base").resolve()
    profile = opts["link"]
    use_link = profile != "none"
    ports = {k: free_port() for k in ("robot", "relay", "base_link", "base", "control", "ui")}
    robot_ep, base_ep = f"tcp/127.0.0.1:{ports['robot']}", f"tcp/127.0.0.1:{ports['base']}"
    seed = opts["seed"]
    peers = [f"{n}=tcp/127.0.0.1:{free_port()}" for n in ("camera", "filter", "detector")]
    sections = {
        "zenoh": {"connect": [robot_ep], "router_listen": [robot_ep]},
        "runtime": {"state_dir": str(state), "torch_threads": 1},
        "camera": {"fps": opts["fps"], "loop": True},
        "replay": {"dataset": opts["dataset"], "seed": seed, "max_images": opts["max_images"]},
        "memory": {"seed": seed},
        "base": {"data_dir": str(base_dir)},
        "ui": {"port": ports["ui"]},
        "trainer": {"image_root": str(base_dir)},
        "link": {"base_router_listen": base_ep, "base_link_listen": f"127.0.0.1:{ports['base_link']}",
                 "relay_listen": f"127.0.0.1:{ports['relay']}", "control": f"127.0.0.1:{ports['control']}",
                 "robot_peers": peers, "seed": seed},
    }
    if opts.get("ratio") is not None:
        sections["trainer"]["ratio"] = float(opts["ratio"])
    if opts.get("target_ratio") is not None:
        sections["filter"] = {"target_ratio": float(opts["target_ratio"])}
    if opts.get("checkpoint"):
        sections["detector"] = {"checkpoint": opts["checkpoint"]}
        sections["trainer"]["checkpoint"] = opts["checkpoint"]
    config = write_config(run_dir / "config.toml", sections)
    cfg = load_config(str(config), env={})
    replay = replay_from_config(cfg)
    pass_len = len(replay)
    frames = pass_len * opts["passes"]
    notes = []
    if not use_link:
        notes.append("no link emulator (--link none): every service on one zenoh router")
    if not opts["detector"]:
        notes.append(f"memory only: {opts['why_no_detector']}")

    procs = Supervisor(run_dir / "logs", env={"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}, cwd=REPO_ROOT)

    def start(name: str, *args: str) -> None:
        procs.start(name, cli_command(config, *args))

    monitor = operator = tap = None
    stop_operator = threading.Event()
    op_thread = None
    record: dict = {"name": name, "params": {k: v for k, v in opts.items() if k not in ("why_no_detector",)},
                    "frames": frames, "pass_len": pass_len, "notes": notes}
    try:
        t_start = time.monotonic()
        base_connect = [base_ep] if use_link else [robot_ep]
        robot_args = ("--mode", "peer") if use_link else ()   # robot services: peers on the link
        if use_link:
            start("base-router", "link", "router")
            start("link", "link", "relay")
        else:
            start("router", "router")
        start("inbox", "base", "inbox", "--connect", *base_connect)
        start("ui", "ui", "--connect", *base_connect)
        start("filter", "robot", "filter", *robot_args)
        if opts["detector"]:
            start("trainer", "base", "trainer", "--connect", *base_connect)
            start("detector", "robot", "detector", *robot_args)
        if use_link:   # a robot peer of the others that does not go through the link
            from services.link.topology import robot_peer_config
            monitor = Monitor(cfg, robot_peer_config(cfg, "monitor", through_link=False), base_connect[0],
                              cfg.bus.robot_id)
            tap = LinkTap(cfg, base_ep, cfg.bus.robot_id)
        else:
            from shared.wire.bus import zenoh_config
            monitor = Monitor(cfg, zenoh_config(cfg.zenoh), robot_ep, cfg.bus.robot_id)
        ui_url = f"http://127.0.0.1:{ports['ui']}"
        robot_id = cfg.bus.robot_id

        def base_sees_robot() -> bool:
            try:
                panel = _http_json(ui_url + "/api/status")
            except (OSError, ValueError):
                return False
            return panel["inbox"]["up"] and any(r["robot"] == robot_id and r["link"] == "up" and any(
                s["name"] == "filter" and s["alive"] for s in r["services"]) for r in panel["robots"])

        def services_up() -> bool:
            monitor.poll()
            need = {"filter"} | ({"detector"} if opts["detector"] else set())
            return need <= set(monitor.status) and (not opts["detector"] or monitor.trainer is not None)

        _wait(services_up, opts["startup_timeout"], procs, "filter" + (", detector and trainer" if opts["detector"] else ""))
        _wait(base_sees_robot, max(10.0, opts["startup_timeout"] - (time.monotonic() - t_start)), procs,
              "the base (inbox + UI) to see the robot" + (" through the link" if use_link else ""))
        record["startup_s"] = time.monotonic() - t_start
        log.info("%s: services up in %.1f s", name, record["startup_s"])
        if use_link and PROFILES[profile]:
            from services.link.control import call
            prof = PROFILES[profile]
            if "set" in prof:
                call(cfg.link.control, "POST", "/set", prof["set"])
            if "schedule" in prof:
                call(cfg.link.control, "POST", "/schedule", prof["schedule"])
            notes.append(f"link profile {profile}: {json.dumps(prof)}")

        operator = OperatorSim(UiClient(ui_url), replay_truth(replay), opts["k"], opts["operator_delay"])
        op_thread = threading.Thread(target=operator.run, args=(stop_operator,), daemon=True, name="operator")
        op_thread.start()
        record["t0"] = time.time()
        start("camera", "robot", "camera", *robot_args)
        mission_timeout = frames / opts["fps"] * 2.0 + 60.0
        _wait(lambda: (monitor.poll(), monitor.max_frame() >= frames - 1)[1], mission_timeout, procs,
              f"the camera's {frames} frames")
        procs.stop("camera")
        record["camera_s"] = time.time() - record["t0"]
        log.info("%s: camera done (%d frames in %.1f s); draining", name, frames, record["camera_s"])

        t_cam = time.time()
        calm_since = [None]

        def drained() -> bool:
            monitor.poll()
            f = monitor.status.get("filter", {})
            empty = f.get("stamp", 0) > t_cam and f["counters"].get("outbox_count", 1) == 0
            quiet = empty and operator.idle()
            calm_since[0] = (calm_since[0] or time.monotonic()) if quiet else None
            return calm_since[0] is not None and time.monotonic() - calm_since[0] > 3.0

        try:
            _wait(drained, opts["drain_timeout"], procs, "the outbox to drain and the operator to finish")
        except TimeoutError as e:
            notes.append(f"{name}: {e} (outbox {monitor.status.get('filter', {}).get('counters', {}).get('outbox_count')},"
                         f" pending {operator.pending}); reported as it stood")
        record["mission_s"] = time.time() - record["t0"]
        monitor.poll()
        stop_operator.set()
        op_thread.join(opts["operator_delay"] + 10)
        if use_link:
            from services.link.control import call
            try:
                record["link"] = call(cfg.link.control, "GET", "/status")["counters"]
                record["link_keys"] = tap.snapshot()
            except OSError as e:
                notes.append(f"link status not read: {e}")
        try:
            page = _http_json(ui_url + "/api/scenes?status=all&limit=1000", timeout=10)
            record["scenes_stored"] = int(page["total"])
            record["scene_bytes"] = sum((base_dir / s["image"]).stat().st_size for s in page["scenes"]
                                        if (base_dir / s["image"]).is_file())
        except (OSError, ValueError) as e:
            notes.append(f"base scenes not read: {e}")
    finally:
        stop_operator.set()
        procs.stop_all()
        if tap is not None:
            tap.close()
        if monitor is not None:
            monitor.poll()
            monitor.close()
    record["counters"] = {**monitor.status.get("filter", {}).get("counters", {})}
    record["detector_counters"] = monitor.status.get("detector", {}).get("counters", {})
    record["trainer_status"] = monitor.trainer
    record["frame_bytes"] = sum(b for s, (_, b) in monitor.frames.items() if s < frames)
    record["frames_seen"] = sum(1 for s in monitor.frames if s < frames)
    record["scores"] = monitor.scores
    record["detections"] = monitor.detections
    if monitor.inbox.overflowed:
        notes.append(f"the monitor's queue was full: {monitor.inbox.overflowed} messages not recorded "
                     "(lost scores are counted as such)")
    record["decisions"] = operator.records() if operator else []
    record["ground_truth"] = _mission_gt(replay, pass_len, frames)
    # the interesting-class boxes of every frame that has one (frame pixels), to tell a detection
    # on the object from one elsewhere
    truth = replay_truth(replay)
    record["frame_truth"] = {str(f): [[*map(float, b), c] for b, c in truth(f)] for f in range(frames) if truth(f)}
    record["interesting_classes"] = list(replay.interesting_classes)
    record["replay_sources"] = sorted({str(replay.dataset.images[s.image_index].path) for s in replay.segments})
    heads_dir = run_dir / "heads"
    heads_dir.mkdir(exist_ok=True)
    record["heads"] = []
    for i, (t, payload) in enumerate(monitor.heads):
        (heads_dir / f"{i:04d}.msgpack").write_bytes(payload)
        record["heads"].append({"t": t - record.get("t0", t), "file": f"heads/{i:04d}.msgpack",
                                "classes": [c for c in _head_classes(payload) if c]})
    return record


def _head_classes(payload: bytes) -> list[str]:
    from shared.wire.protocol import HeadUpdate, ProtocolError, decode
    try:
        return list(decode(HeadUpdate, payload).slot_names[1:])
    except ProtocolError:
        return []


def _mission_gt(replay, pass_len: int, frames: int) -> list[int]:
    from eval.mission.report import mission_ground_truth
    return mission_ground_truth(replay.interesting_frames(), pass_len, frames)


# ---------------------------------------------------------------------------------------------
# Offline: the held-out AP of every head the robot received
# ---------------------------------------------------------------------------------------------
class HeadEvaluator:
    """The base checkpoint once, the held-out images' box-head features once; AP per head."""

    def __init__(self, checkpoint: str, backbone_weights: str, dataset: str, exclude: set[str], n_images: int,
                 seed: int = 0):
        from shared.detection.data import build_eval_cache, load_split
        from shared.detection.model import last_layer, load_checkpoint

        self.model = load_checkpoint(checkpoint, backbone_weights)
        self.base_classes = list(last_layer(self.model).class_names)
        images, names = load_split(dataset, ["valid", "test"])
        self.novel_all = [c for c in names if c not in self.base_classes]
        held = [im for im in images if str(Path(im.path)) not in exclude]
        rng = random.Random(seed)
        with_novel = [im for im in held if set(im.labels) & set(self.novel_all)]
        others = [im for im in held if im not in with_novel]
        rng.shuffle(with_novel)
        rng.shuffle(others)
        self.images = (with_novel[: max(1, 2 * n_images // 3)] + others)[:n_images]
        self.cache = build_eval_cache(self.model, self.images, progress=False)

    def ap(self, head_payload: bytes | None, classes: list[str]) -> dict:
        from shared.detection.data import coco_ap, predict_from_cache
        from shared.detection.model import last_layer
        from shared.detection.headsync import predictor_from_head
        from shared.wire.protocol import HeadUpdate, decode

        if head_payload is None:
            pred, version = last_layer(self.model), 0
        else:
            msg = decode(HeadUpdate, head_payload)
            pred, version = predictor_from_head(msg, last_layer(self.model)), msg.version
        res = coco_ap(self.images, predict_from_cache(self.model, self.cache, pred), pred.slot_names, classes)
        return {"version": version, **res}


def evaluate_heads(record: dict, run_dir: Path, evaluator: HeadEvaluator) -> None:
    """Fill ``record['ap']`` (novel-class AP per head version, over mission time) and its novel classes."""
    novel = [c for c in record["interesting_classes"] if c not in evaluator.base_classes]
    record["novel_classes"] = novel
    record["ap_images"] = len(evaluator.images)
    if not novel:
        record["notes"].append("no novel class in the stream: no AP to measure")
        return
    applied = {d.head_version for d in record["detections"]} | {record.get("detector_counters", {}).get("head_version", 0)}
    rows = [{"t": 0.0, "applied": True, **evaluator.ap(None, novel)}]
    seen = {0}
    for h in record["heads"]:
        payload = (run_dir / h["file"]).read_bytes()
        res = evaluator.ap(payload, novel)
        if res["version"] in seen:
            continue
        seen.add(res["version"])
        rows.append({"t": h["t"], "applied": res["version"] in applied, "classes": h.get("classes", []), **res})
    record["ap"] = rows


# ---------------------------------------------------------------------------------------------
# The command
# ---------------------------------------------------------------------------------------------
def resolve_options(args, cfg) -> dict:
    quick = QUICK if args.quick else {}
    ckpt = str(base_checkpoint(cfg.detector.checkpoint))
    dataset = args.dataset or cfg.replay.dataset or (str(aquarium_dir()) if aquarium_dir().exists() else "")
    detector, why = True, ""
    if args.no_detector:
        detector, why = False, "--no-detector"
    elif not Path(ckpt).exists():
        detector, why = False, f"no base detector checkpoint at {ckpt} (the detector and trainer need it)"
    if not dataset:
        raise SystemExit("airint eval mission: no data set (give --dataset, or put the aquarium set at "
                         f"{aquarium_dir()})")

    def pick(name, default):
        v = getattr(args, name)
        return v if v is not None else quick.get(name, default)

    return {"dataset": str(Path(dataset).resolve()), "max_images": pick("max_images", 60),
            "passes": max(1, pick("passes", 2)), "fps": pick("fps", 5.0),
            "operator_delay": pick("operator_delay", 2.0), "eval_images": pick("eval_images", 100),
            "ratio": args.ratio if args.ratio is not None else cfg.trainer.ratio,
            "target_ratio": args.target_ratio, "detector": detector, "why_no_detector": why,
            "checkpoint": str(Path(ckpt).resolve()) if detector else "", "quick": bool(args.quick),
            "startup_timeout": args.startup_timeout, "drain_timeout": args.drain_timeout}


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def run(args, cfg) -> int:
    from services.runtime import limit_threads
    from shared.logs import setup_logging
    from eval.mission.report import write_report

    setup_logging("eval-mission", cfg.runtime.log_level)
    limit_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    base = resolve_options(args, cfg)
    # SIGTERM (a CI timeout, `kill`) unwinds like Ctrl-C, so every run's `finally` stops its processes
    signal.signal(signal.SIGTERM, _interrupt)
    records, failed = [], []
    for profile in args.link:
        for k in args.k:
            for seed in args.seeds:
                name = f"{profile}-k{k}-s{seed}"
                opts = {**base, "link": profile, "k": k, "seed": seed}
                run_dir = out / "runs" / name
                log.info("run %s (%s)", name, ", ".join(f"{a}={opts[a]}" for a in ("max_images", "passes", "fps",
                                                                                    "operator_delay", "detector")))
                try:
                    rec = run_once(name, run_dir, opts, cfg)
                except (RuntimeError, TimeoutError, OSError) as e:
                    log.error("run %s failed: %s (logs in %s)", name, e, run_dir / "logs")
                    failed.append(f"run {name} failed: {str(e).splitlines()[0]} (logs in {run_dir / 'logs'})")
                    continue
                (run_dir / "record.json").write_text(json.dumps(rec, default=_jsonable))
                records.append((rec, run_dir))
    if not records:
        print("airint eval mission: every run failed:\n" + "\n".join(failed), file=sys.stderr)
        return 1
    records[0][0]["notes"].extend(failed)
    if base["detector"]:
        exclude = {s for rec, _ in records for s in rec["replay_sources"]}
        log.info("held-out AP of the recorded heads (%d images)", base["eval_images"])
        evaluator = HeadEvaluator(base["checkpoint"], cfg.backbone.weights, base["dataset"], exclude,
                                  base["eval_images"])
        for rec, run_dir in records:
            evaluate_heads(rec, run_dir, evaluator)
            (run_dir / "record.json").write_text(json.dumps(rec, default=_jsonable))
    argv = sys.argv[sys.argv.index("mission") + 1:] if "mission" in sys.argv else []
    header = (f"`airint eval mission {' '.join(argv)}` on "
              f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; stream {Path(base['dataset']).name}, "
              f"{base['max_images']} source images x {base['passes']} passes at {base['fps']:g} fps; "
              f"operator delay {base['operator_delay']:g} s; trainer r = {base['ratio']:g}; "
              f"detector {'on' if base['detector'] else 'off (' + base['why_no_detector'] + ')'}; "
              f"{os.cpu_count()} CPU cores, 1 torch thread per service.")
    report = write_report(out, [rec for rec, _ in records], header=header)
    print((out / "summary.md").read_text())
    print(f"airint eval mission: report in {out}/ (summary.md, tables.json, {len(report['plots'])} plots)"
          + (f"; {len(failed)} run(s) failed" if failed else ""))
    return 1 if failed else 0
