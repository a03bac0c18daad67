"""``airint run``: the whole system on one machine, one console, Ctrl-C stops it all.

Each service is its own process (``python -m cli ...``); their output is read line by
line, echoed to this console (every service prefixes its own log lines) and appended to
``{state_dir}/logs/{name}.log``. On Ctrl-C/SIGTERM every child gets SIGTERM, then SIGKILL after
a grace period, so no orphan survives.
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

from services.runtime import stop_event


def service_commands(config_path: str | None, cfg=None) -> list[tuple[str, list[str]]]:
    """(name, argv) of every local service, in start order.

    With ``cfg`` and ``link.enabled`` (docs/link.md): a robot router, the link emulator and a base
    router; robot services use the robot router (``zenoh.connect``), base services the base router.
    Without ``cfg``: one router for everything.
    """
    opts = ["--config", config_path] if config_path else []
    base = [sys.executable, "-m", "cli"] + opts
    if cfg is None or not cfg["link"]["enabled"]:
        return [
            ("router", base + ["router"]),
            ("camera", base + ["robot", "camera"]),
            ("filter", base + ["robot", "filter"]),
            ("inbox", base + ["base", "inbox"]),
            ("ui", base + ["ui"]),
            ("trainer", base + ["base", "trainer"]),
            ("detector", base + ["robot", "detector"]),
        ]
    link = [sys.executable, "-m", "services.link"] + opts      # light: no torch import
    to_base = ["--connect", cfg["link"]["base_router_listen"]]
    # the page's link panel drives this relay unless the config names its own link controls
    link_panel = [] if cfg["ui"]["link_controls"] else ["--link-control", cfg["link"]["control"]]
    return [
        ("base-router", link + ["router", "--side", "base"]),
        ("link", link + ["relay"]),
        ("robot-router", link + ["router", "--side", "robot"]),
        ("camera", base + ["robot", "camera"]),
        ("filter", base + ["robot", "filter"]),
        ("inbox", base + ["base", "inbox"] + to_base),
        ("ui", base + ["ui"] + to_base + link_panel),
        ("trainer", base + ["base", "trainer"] + to_base),
        ("detector", base + ["robot", "detector"]),
    ]


def _pump(name: str, proc: subprocess.Popen, log_path: Path, lock: threading.Lock) -> None:
    with open(log_path, "a", buffering=1) as log:
        for line in proc.stdout:
            log.write(line)
            with lock:
                sys.stdout.write(line if line.startswith(tuple("0123456789")) else f"[{name}] {line}")
                sys.stdout.flush()


def main(cfg, config_path: str | None = None, fresh: bool = False, duration: float = 0.0) -> int:
    stop = stop_event()
    state = Path(cfg["runtime"]["state_dir"])
    if fresh and state.exists():
        shutil.rmtree(state)
    logs = state / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    lock = threading.Lock()
    procs: list[tuple[str, subprocess.Popen]] = []
    for name, argv in service_commands(config_path, cfg):
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
        threading.Thread(target=_pump, args=(name, proc, logs / f"{name}.log", lock), daemon=True).start()
        procs.append((name, proc))
        if name in ("router", "robot-router"):
            time.sleep(0.5)  # clients retry anyway; this just keeps the first log lines tidy
    ui = cfg["ui"]
    print(f"airint run: {len(procs)} processes up; logs in {logs}/; Ctrl-C stops everything", flush=True)
    if any(name == "ui" for name, _ in procs):
        print(f"open http://{ui['host']}:{ui['port']}", flush=True)
    if any(name == "link" for name, _ in procs):
        print(f"the robot-base link is emulated: `airint link status`, `airint link set --down`, "
              f"`airint link set --loss 30 --delay-ms 100 --rate-kbit 1000` (control {cfg['link']['control']})", flush=True)
    deadline = time.monotonic() + duration if duration > 0 else float("inf")
    code = 0
    while not stop.wait(0.5) and time.monotonic() < deadline:
        dead = [(n, p.returncode) for n, p in procs if p.poll() is not None]
        if dead:
            print(f"airint run: {dead[0][0]} exited with code {dead[0][1]}; stopping the rest", flush=True)
            code = 1
            break
    for _, p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    end = time.monotonic() + 10
    for _, p in reversed(procs):
        try:
            p.wait(max(0.1, end - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
    print("airint run: all processes stopped", flush=True)
    return code
