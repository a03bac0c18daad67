"""The chaos tests' worlds: real processes, the robot and base sides joined only by an impaired link.

:class:`World` (root): two network namespaces joined only by the TUN forwarder, which drops and
delays real IP packets::

  netns robot (10.77.0.1)                                  netns base (10.77.0.2)
  camera ◀─▶ filter ◀─▶ detector   ══ TUN forwarder ══▶  base router 10.77.0.2:7450
  (zenoh peers, 127.0.0.1:7451-3;  each peer: one TCP     127.0.0.1:7449 ◀─ inbox, UI, trainer
   the product's topology)         connection per band

:class:`RelayWorld` (no root needed): the same processes on loopback, the robot peers and the base
router joined by the TCP relay (``services/link/relay.py``). It cannot drop packets (loss becomes a retransmission
stall, as TCP makes of it) but blacks out, resets, delays and limits the rate the same way, so
the recovery guarantees are checked without root too.

The test reads the evidence from files: the robot's outbox database (persistent counters, what
waits) and the base store (what arrived, how often). ``close`` stops every process and removes
what the world set up (namespaces, forwarder, relay), whatever happened.
"""
from __future__ import annotations

import json
import os
import sqlite3
import subprocess
import threading
import time
import urllib.request
from pathlib import Path

import cv2
import numpy as np

from services.link.emulator import LinkSettings
from services.link.control import LinkControl, serve_control
from services.link.tun import BASE_IP, NetnsPair, TunForwarder
from tests.chaos_helpers import RelayThread
from tests.procs import REPO, Service, free_port, merge_report

ROBOT = "chaosbot"
ROBOT_PEERS = ("camera=tcp/127.0.0.1:7451", "filter=tcp/127.0.0.1:7452", "detector=tcp/127.0.0.1:7453")  # robot netns
BASE_ROUTER = "tcp/127.0.0.1:7449"      # inside the base netns
LINK = f"{BASE_IP}:7450"
UI_PORT = 8000                          # inside the base netns
REPORT = REPO / "test-artifacts" / "chaos-report.json"

FAST = {"AIRINT__OUTBOX__RESEND_TIMEOUT_S": "2.0", "AIRINT__RUNTIME__STATUS_PERIOD_S": "0.5",
        "AIRINT__RUNTIME__LOG_LEVEL": '"INFO"'}


def make_frames(folder: Path, n: int, seed: int = 0, size: tuple[int, int] = (320, 240)) -> Path:
    """``n`` distinct scenes (coloured blocks on noise), so every frame scores differently."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    w, h = size
    for i in range(n):
        img = rng.integers(0, 60, (h, w, 3), dtype=np.uint8)
        for _ in range(1 + i % 3):
            x, y = int(rng.integers(0, w - 90)), int(rng.integers(0, h - 70))
            cv2.rectangle(img, (x, y), (x + int(rng.integers(30, 90)), y + int(rng.integers(20, 70))),
                          [int(c) for c in rng.integers(80, 255, 3)], -1)
        cv2.imwrite(str(folder / f"{i:04d}.jpg"), img, [cv2.IMWRITE_JPEG_QUALITY, 90])
    return folder


class NsProcess(Service):
    """``ip netns exec NS python -m MODULE ARGS``, its output also in ``LOG_DIR/NAME.log``."""

    wait_timeout = 60.0

    def __init__(self, name: str, netns: str, module: str, args: list[str], env: dict | None = None,
                 log_dir: Path | None = None):
        super().__init__(name, args, env, module=module, prefix=["ip", "netns", "exec", netns],
                         log_path=log_dir / f"{name}.log" if log_dir else None)


class World:
    kind = "tun"
    robot_peers, base_router, ui_port = ROBOT_PEERS, BASE_ROUTER, UI_PORT   # inside the namespaces

    def __init__(self, tmp: Path, settings: LinkSettings | None = None, seed: int = 0,
                 bands: tuple[str, ...] | None = None, outbox: dict | None = None):
        self._common(tmp, bands, outbox)
        self.pair = NetnsPair()
        self.control = self.fwd = self.server = None
        try:
            # The robot peers' reconnect SYNs at most ~1 s apart after any outage (docs/link.md):
            # an attempt gives up after ((2 << 3) - 1) x 1 s = 15 s, all its SYNs 1 s apart (linear
            # timeouts, kernel >= 6.7), then zenoh retries anew 0.5 s later.
            for setting in ("net.ipv4.tcp_syn_retries=3", "net.ipv4.tcp_syn_linear_timeouts=16"):
                subprocess.run(self.pair.exec_prefix("robot") + ["sysctl", "-qw", setting], check=False, timeout=10)
            self.control = LinkControl(settings, seed)
            self.fwd = TunForwarder(self.control, self.pair.robot, self.pair.base)
            self.control_addr = f"127.0.0.1:{free_port()}"
            self.server = serve_control(self.control, "127.0.0.1", int(self.control_addr.split(":")[1]))
            self._base_router(LINK, LINK)
        except BaseException:
            self.close()
            raise

    def _common(self, tmp: Path, bands, outbox) -> None:
        self.tmp = tmp
        self.logs = tmp / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)
        self.procs: dict[str, NsProcess] = {}
        self.state = tmp / "robot-state"
        self.data = tmp / "base-data"
        if bands is None:   # AIRINT_CHAOS_BANDS="" runs the suite over one TCP link
            env_bands = os.environ.get("AIRINT_CHAOS_BANDS")
            bands = ("0-3", "4-7") if env_bands is None else tuple(b for b in env_bands.split(",") if b)
        self.bands = bands
        self.env = {**FAST, "AIRINT__LINK__PRIORITY_BANDS": json.dumps(list(bands))}
        for k, v in (outbox or {}).items():
            self.env[f"AIRINT__OUTBOX__{k.upper()}"] = str(v)

    def _base_router(self, base_link: str, robot_link: str) -> None:
        """The base router, listening for the link on ``base_link``; the robot peers will reach it
        through ``robot_link``."""
        self.robot_link = robot_link
        self.start("base-router", "base", "cli", ["link", "router", "--listen", self.base_router, "--link", base_link])
        assert self.procs["base-router"].wait_for_output("base router", 30), self.procs["base-router"].output

    def robot_bus(self) -> list[str]:
        """A robot service's flags: a zenoh peer of the others, through the link to the base router."""
        return ["--robot-id", ROBOT, "--mode", "peer", "--link", self.robot_link, "--peers", *self.robot_peers]

    def probe_peer(self) -> list[str]:
        """``tests.chaos_probe``'s flags for a robot-side probe: a peer of the robot services, as they are."""
        return ["--peer", "--link", self.robot_link, "--peers", *self.robot_peers]

    # -- processes
    def _process(self, name: str, side: str, module: str, args: list[str], env: dict) -> Service:
        ns = self.pair.robot if side == "robot" else self.pair.base
        return NsProcess(name, ns, module, args, env, self.logs)

    def start(self, name: str, side: str, module: str, args: list[str], env: dict | None = None) -> Service:
        old = self.procs.get(name)
        if old is not None and old.alive():
            raise RuntimeError(f"{name} is running")
        p = self._process(name, side, module, args, {**self.env, **(env or {})})
        self.procs[name] = p
        return p

    def start_filter(self, **env) -> NsProcess:
        p = self.start("filter", "robot", "cli",
                       ["robot", "filter", *self.robot_bus(), "--state-dir", str(self.state),
                        "--threshold-mode", "fixed", "--threshold", "0.0"], env)
        assert p.wait_for_output("scoring frames", 120), p.output
        return p

    def start_camera(self, frames: Path, fps: float, loop: bool = False) -> NsProcess:
        return self.start("camera", "robot", "cli",
                          ["robot", "camera", *self.robot_bus(), "--source", str(frames),
                           "--fps", str(fps), "--loop" if loop else "--no-loop"])

    def start_inbox(self) -> NsProcess:
        p = self.start("inbox", "base", "cli",
                       ["base", "inbox", "--connect", self.base_router, "--data-dir", str(self.data)])
        assert p.wait_for_output("storing scenes", 60), p.output
        return p

    def start_ui(self) -> NsProcess:
        p = self.start("ui", "base", "cli",
                       ["ui", "--connect", self.base_router, "--data-dir", str(self.data), "--port", str(self.ui_port)])
        assert wait_for(lambda: self.ui_get("/api/status") is not None, 60), p.output
        return p

    # -- the UI inside the base namespace (HTTP from a thread that entered it)
    def _http(self, method: str, path: str, body: dict | None, timeout: float):
        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(f"http://127.0.0.1:{self.ui_port}{path}", data=data, method=method,
                                     headers={"Content-Type": "application/json"})
        try:
            with urllib.request.urlopen(req, timeout=timeout) as r:
                return json.loads(r.read())
        except (OSError, ValueError):
            return None

    def ui_call(self, method: str, path: str, body: dict | None = None, timeout: float = 10.0):
        result: list = [None]

        def run():
            from services.link.tun import _setns
            _setns(f"/run/netns/{self.pair.base}")
            result[0] = self._http(method, path, body, timeout)

        t = threading.Thread(target=run, daemon=True)   # setns changes only this thread's namespace
        t.start()
        t.join(timeout + 2)
        return result[0]

    def ui_get(self, path: str):
        return self.ui_call("GET", path)

    # -- evidence
    def outbox(self) -> dict:
        """The robot's persistent outbox counters and what still waits (seq → score)."""
        path = self.state / ROBOT / "outbox.sqlite"
        if not path.exists():
            return {"counters": {}, "waiting": {}}
        db = sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=10)
        try:
            counters = dict(db.execute("SELECT name, value FROM counters").fetchall())
            waiting = dict(db.execute("SELECT seq, score FROM outbox").fetchall())
            applied = [r[0] for r in db.execute("SELECT id FROM applied_feedback ORDER BY applied, rowid")]
        finally:
            db.close()
        return {"counters": counters, "waiting": waiting, "applied_feedback": applied}

    def feedback_acked(self) -> int:
        """The highest verdict fseq the base has the robot's ack for."""
        from services.base.store import DB_NAME
        path = self.data / DB_NAME
        if not path.exists():
            return 0
        db = sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=10)
        try:
            row = db.execute("SELECT acked FROM feedback_acks WHERE robot = ?", (ROBOT,)).fetchone()
        except sqlite3.OperationalError:
            return 0
        finally:
            db.close()
        return int(row[0]) if row else 0

    def base_scenes(self) -> list[dict]:
        """Scenes in the base store in arrival order: seq, score, copies, received."""
        from services.base.store import DB_NAME
        path = self.data / DB_NAME
        if not path.exists():
            return []
        db = sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=10)
        db.row_factory = sqlite3.Row
        try:
            rows = db.execute("SELECT id, seq, score, copies, received FROM scenes WHERE robot = ? ORDER BY id",
                              (ROBOT,)).fetchall()
        except sqlite3.OperationalError:
            return []
        finally:
            db.close()
        return [dict(r) for r in rows]

    def _stop_processes(self) -> None:
        for p in reversed(list(self.procs.values())):
            try:
                p.stop(timeout=10)
            except Exception:
                pass

    def close(self) -> None:
        self._stop_processes()
        if self.server is not None:
            self.server.shutdown()
        if self.control is not None:
            self.control.stop_schedule()
        if self.fwd is not None:
            self.fwd.close()
        self.pair.close()


class RelayWorld(World):
    """:class:`World`'s processes on loopback, the robot peers and the base router joined by the TCP relay (no root)."""

    kind = "relay"

    def __init__(self, tmp: Path, settings: LinkSettings | None = None, seed: int = 0,
                 bands: tuple[str, ...] | None = None, outbox: dict | None = None):
        self._common(tmp, bands, outbox)
        self.robot_peers = tuple(f"{n}=tcp/127.0.0.1:{free_port()}" for n in ("camera", "filter", "detector"))
        self.base_router = f"tcp/127.0.0.1:{free_port()}"
        self.ui_port = free_port()
        base_link = f"127.0.0.1:{free_port()}"
        self.relay = self.server = None
        try:
            self.relay = RelayThread(("127.0.0.1", int(base_link.rsplit(":", 1)[1])), settings, seed)
            self.control, self.control_addr = self.relay.control, self.relay.control_addr
            self._base_router(base_link, self.relay.endpoint)
        except BaseException:
            self.close()
            raise

    def _process(self, name: str, side: str, module: str, args: list[str], env: dict) -> Service:
        return Service(name, args, env, module=module, log_path=self.logs / f"{name}.log")

    def ui_call(self, method: str, path: str, body: dict | None = None, timeout: float = 10.0):
        return self._http(method, path, body, timeout)

    def close(self) -> None:
        self._stop_processes()
        if self.relay is not None:
            self.relay.close()


def wait_for(predicate, timeout: float, period: float = 0.2) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            if predicate():
                return True
        except (sqlite3.Error, OSError):
            pass
        time.sleep(period)
    return bool(predicate())


def latency_samples(path: Path) -> list[tuple[float, float]]:
    """``(sent, latency)`` of every probe sample a listener wrote."""
    out = []
    for line in path.read_text().splitlines() if path.exists() else []:
        try:
            sent, got = map(float, line.split())
        except ValueError:
            continue
        out.append((sent, got - sent))
    return out


def write_report(scenario: str, result: dict) -> None:
    """Merge one scenario's figures into test-artifacts/chaos-report.json."""
    merge_report(REPORT, scenario, result)
