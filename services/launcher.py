"""``airint run``: the whole system on one machine, one console, Ctrl-C stops it all; and the
:class:`Supervisor` that runs the child processes for it and for ``airint eval mission``.

Each service is its own process (``python -m cli ...``); their output is read line by
line, echoed to this console (every service prefixes its own log lines) and appended to
``{state_dir}/logs/{name}.log``. On Ctrl-C/SIGTERM every child gets SIGINT, then SIGTERM and
SIGKILL after grace periods, and dies with this process even if it is killed, so no orphan
survives.
"""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Mapping, Sequence

from services.runtime import stop_event


def cli_command(config_path: str | os.PathLike | None, *args: str) -> list[str]:
    """``python -m cli [--config PATH] ARGS``: ``airint ARGS`` with this interpreter."""
    return [sys.executable, "-m", "cli", *(["--config", str(config_path)] if config_path else []), *args]


def service_commands(config_path: str | None, cfg=None) -> list[tuple[str, list[str]]]:
    """(name, argv) of every local service, in start order.

    With ``cfg`` and ``link.enabled`` (docs/link.md): the base router, the link emulator and the
    robot services as zenoh peers (``--mode peer``: linked to each other on the robot and through
    the link to the base router); base services use the base router. Without ``cfg``: one router
    for everything.
    """
    base = cli_command(config_path)
    if cfg is None or not cfg.link.enabled:
        return [
            ("router", base + ["router"]),
            ("camera", base + ["robot", "camera"]),
            ("filter", base + ["robot", "filter"]),
            ("inbox", base + ["base", "inbox"]),
            ("ui", base + ["ui"]),
            ("trainer", base + ["base", "trainer"]),
            ("detector", base + ["robot", "detector"]),
        ]
    link = base + ["link"]      # the parser imports nothing heavy: a router or the relay starts light
    to_base = ["--connect", cfg.link.base_router_listen]
    peer = ["--mode", "peer"]
    # the page's link panel drives this relay unless the config names its own link controls
    link_panel = [] if cfg.ui.link_controls else ["--link-control", cfg.link.control]
    return [
        ("base-router", link + ["router"]),
        ("link", link + ["relay"]),
        ("camera", base + ["robot", "camera"] + peer),
        ("filter", base + ["robot", "filter"] + peer),
        ("inbox", base + ["base", "inbox"] + to_base),
        ("ui", base + ["ui"] + to_base + link_panel),
        ("trainer", base + ["base", "trainer"] + to_base),
        ("detector", base + ["robot", "detector"] + peer),
    ]


def _die_with_parent_preexec():
    """``preexec_fn`` of every child: SIGTERM it when its parent dies, even by SIGKILL (Linux:
    PR_SET_PDEATHSIG). Resolved here, before any fork: the child then only makes the call."""
    if not sys.platform.startswith("linux"):
        return None
    import ctypes

    prctl = ctypes.CDLL("libc.so.6", use_errno=True).prctl
    return lambda: prctl(1, signal.SIGTERM)  # 1 = PR_SET_PDEATHSIG


class Supervisor:
    """Named child processes, each logging to ``{logs}/{name}.log``; :meth:`stop_all` ends them.

    Every child runs in its own session (so its process group is its own: a stop reaches whatever
    it started, and a terminal's Ctrl-C reaches only the supervisor, which stops the children in
    order) and dies with the supervisor (SIGTERM when the thread that started it exits: start
    children from the main thread). ``echo``: the children's output also goes to this console,
    each line under ``[name]`` unless it is already a service log line (those start with a
    timestamp and name their service). ``env`` is added to this process's environment.
    """

    def __init__(self, logs: Path, env: Mapping[str, str] | None = None, cwd: str | os.PathLike | None = None,
                 echo: bool = False):
        self.logs, self.cwd, self.echo = Path(logs), cwd, echo
        self.env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        self.procs: dict[str, subprocess.Popen] = {}
        self.stopped: set[str] = set()  # stopped on purpose: not a failure
        self._pumps: list[threading.Thread] = []
        self._console = threading.Lock()
        self._death_signal = _die_with_parent_preexec()
        self.logs.mkdir(parents=True, exist_ok=True)

    def start(self, name: str, argv: Sequence[str]) -> subprocess.Popen:
        """Start ``argv`` as child ``name`` (its output appended to ``{logs}/{name}.log``)."""
        log_path = self.logs / f"{name}.log"
        kwargs = dict(cwd=self.cwd, env=self.env, stdin=subprocess.DEVNULL, stderr=subprocess.STDOUT,
                      start_new_session=True, preexec_fn=self._death_signal)
        if self.echo:
            proc = subprocess.Popen(list(argv), stdout=subprocess.PIPE, text=True, errors="replace", **kwargs)
            pump = threading.Thread(target=self._pump, args=(name, proc, log_path), daemon=True, name=f"pump-{name}")
            pump.start()
            self._pumps.append(pump)
        else:
            with open(log_path, "ab") as out:
                proc = subprocess.Popen(list(argv), stdout=out, **kwargs)
        self.procs[name] = proc
        self.stopped.discard(name)
        return proc

    def _pump(self, name: str, proc: subprocess.Popen, log_path: Path) -> None:
        with open(log_path, "a", buffering=1) as log:
            for line in proc.stdout:
                log.write(line)
                with self._console:
                    sys.stdout.write(line if line.startswith(tuple("0123456789")) else f"[{name}] {line}")
                    sys.stdout.flush()

    def dead(self) -> list[tuple[str, int]]:
        """``(name, exit code)`` of every child that exited without being stopped."""
        return [(n, p.returncode) for n, p in self.procs.items() if n not in self.stopped and p.poll() is not None]

    def stop(self, name: str, grace: float = 10.0) -> None:
        self._stop([name], grace)

    def stop_all(self, grace: float = 10.0) -> None:
        """Stop every child (SIGINT to all at once; see :meth:`_stop`); their last lines are echoed."""
        self._stop(list(self.procs), grace)
        for pump in self._pumps:
            pump.join(2.0)

    def _stop(self, names: list[str], grace: float, term_grace: float = 3.0) -> None:
        """SIGINT to each child's group (every service stops cleanly on it), SIGTERM to those still
        running after ``grace`` s, SIGKILL after ``term_grace`` more."""
        self.stopped.update(names)
        procs = [self.procs[n] for n in names if n in self.procs]
        for sig, wait in ((signal.SIGINT, grace), (signal.SIGTERM, term_grace), (signal.SIGKILL, None)):
            running = [p for p in procs if p.poll() is None]
            if not running:
                return
            for p in running:
                try:
                    os.killpg(p.pid, sig)
                except ProcessLookupError:  # exited since poll()
                    pass
            end = None if wait is None else time.monotonic() + wait
            for p in reversed(running):
                try:
                    p.wait(None if end is None else max(0.1, end - time.monotonic()))
                except subprocess.TimeoutExpired:
                    pass

    def tail(self, name: str, n: int = 15) -> str:
        """The last ``n`` lines of child ``name``'s log."""
        try:
            return "".join((self.logs / f"{name}.log").read_text(errors="replace").splitlines(True)[-n:])
        except OSError:
            return ""


def main(cfg, config_path: str | None = None, fresh: bool = False, duration: float = 0.0) -> int:
    stop = stop_event()
    state = Path(cfg.runtime.state_dir)
    if fresh and state.exists():
        shutil.rmtree(state)
    logs = state / "logs"
    children = Supervisor(logs, echo=True)
    for name, argv in service_commands(config_path, cfg):
        children.start(name, argv)
        if name in ("router", "base-router"):
            time.sleep(0.5)  # clients retry anyway; this just keeps the first log lines tidy
    ui = cfg.ui
    print(f"airint run: {len(children.procs)} processes up; logs in {logs}/; Ctrl-C stops everything", flush=True)
    if "ui" in children.procs:
        print(f"open http://{ui.host}:{ui.port}", flush=True)
    if "link" in children.procs:
        print(f"the robot-base link is emulated: `airint link status`, `airint link set --down`, "
              f"`airint link set --loss 30 --delay-ms 100 --rate-kbit 1000` (control {cfg.link.control})", flush=True)
    deadline = time.monotonic() + duration if duration > 0 else float("inf")
    code = 0
    while not stop.wait(0.5) and time.monotonic() < deadline:
        dead = children.dead()
        if dead:
            print(f"airint run: {dead[0][0]} exited with code {dead[0][1]}; stopping the rest", flush=True)
            code = 1
            break
    children.stop_all()
    print("airint run: all processes stopped", flush=True)
    return code
