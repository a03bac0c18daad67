"""``airint run`` (what ``make run`` starts) as a user meets it: every process, the page, Ctrl-C.

The launcher runs in its own process group and gets SIGINT on the whole group, as a terminal's
Ctrl-C delivers it. Ports and state are the test's own, so a user's running demo is untouched.
"""
from __future__ import annotations

import json
import os
import signal
import urllib.request
from pathlib import Path

import pytest

from shared.wire.bus import wait_until
from tests.procs import Service, free_port

pytestmark = [pytest.mark.slow, pytest.mark.zenoh]

SERVICES = ("base-router", "link", "camera", "filter", "inbox", "ui", "trainer", "detector")


def write_config(tmp: Path) -> tuple[Path, int]:
    ui_port = free_port()
    ep = {name: free_port() for name in ("robot", "base", "base_link", "relay", "control", "camera", "filter", "detector")}
    cfg = tmp / "run.toml"
    cfg.write_text(f"""
[zenoh]
connect = ["tcp/127.0.0.1:{ep['robot']}"]
router_listen = ["tcp/127.0.0.1:{ep['robot']}"]
[runtime]
state_dir = "{tmp / 'var'}"
[base]
data_dir = "{tmp / 'var' / 'base'}"
[ui]
port = {ui_port}
[replay]
max_images = 20
[link]
base_router_listen = "tcp/127.0.0.1:{ep['base']}"
base_link_listen = "127.0.0.1:{ep['base_link']}"
relay_listen = "127.0.0.1:{ep['relay']}"
control = "127.0.0.1:{ep['control']}"
robot_peers = ["camera=tcp/127.0.0.1:{ep['camera']}", "filter=tcp/127.0.0.1:{ep['filter']}", "detector=tcp/127.0.0.1:{ep['detector']}"]
""")
    return cfg, ui_port


def scenes(port: int) -> set[tuple[str, int]] | None:
    """(robot, seq) of every stored scene, from the page's API; None while the UI is not up."""
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/scenes?limit=1000", timeout=2) as r:
            return {(s["robot"], s["seq"]) for s in json.load(r)["scenes"]}
    except OSError:
        return None


def descendants(pid: int) -> set[int]:
    """Every process below ``pid`` (from /proc's parent links)."""
    parent = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            parent[int(entry.name)] = int(stat.rsplit(")", 1)[1].split()[1])
    out, frontier = set(), {pid}
    while frontier:
        frontier = {p for p, pp in parent.items() if pp in frontier} - out
        out |= frontier
    return out


def running(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def with_config(cfg: Path) -> list[int]:
    """Processes whose command line names this test's config file."""
    hits = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if str(cfg).encode() in (entry / "cmdline").read_bytes():
                    hits.append(int(entry.name))
            except OSError:
                pass
    return hits


def start(cfg: Path, *flags: str) -> Service:
    run = Service("run", ["--config", str(cfg), "run", *flags], new_session=True)
    assert run.wait_for_output("open http://127.0.0.1:", 60), run.output[-3000:]
    return run


def ctrl_c(run: Service) -> int | None:
    return run.stop(signal.SIGINT, timeout=40)


def test_run_serves_the_page_stops_on_ctrl_c_and_resumes(tmp_path):
    cfg, port = write_config(tmp_path)
    shm_before = set(os.listdir("/dev/shm")) if os.path.isdir("/dev/shm") else set()
    run = start(cfg)
    try:
        assert "the robot-base link is emulated" in run.output
        assert wait_until(lambda: scenes(port) is not None, 60, 0.5), run.output[-3000:]
        # the default replay plays and its scenes cross the emulated link into the base store
        assert wait_until(lambda: scenes(port), 150, 0.5), "no scene reached the page in 150 s:\n" + run.output[-4000:]
        first = scenes(port)
        children = descendants(run.proc.pid)
        assert len(children) >= len(SERVICES), (children, run.output[-2000:])
        for name in SERVICES:
            assert (tmp_path / "var" / "logs" / f"{name}.log").exists(), name
    finally:
        code = ctrl_c(run)
    assert code == 0, run.output[-3000:]
    assert "airint run: all processes stopped" in run.output
    for name in SERVICES:  # one console, each process's lines under its own prefix
        assert f"[{name}] " in run.output, name
    assert not [p for p in children if running(p)], "orphans: " + str([p for p in children if running(p)])
    assert not with_config(cfg)
    if os.path.isdir("/dev/shm"):
        assert set(os.listdir("/dev/shm")) - shm_before == set(), "shared-memory files left behind"

    # a second run resumes the stored state: the first run's scenes are on the page at once
    run = start(cfg)
    try:
        assert wait_until(lambda: scenes(port), 60, 0.5), run.output[-3000:]
        again = scenes(port)
        assert first <= again, (first, again)
    finally:
        assert ctrl_c(run) == 0, run.output[-3000:]

    # --fresh starts over: the store and the robot's outbox are new, so no earlier scene is listed
    # (a fresh outbox numbers its scenes from the clock, above every earlier id)
    run = start(cfg, "--fresh")
    try:
        assert wait_until(lambda: scenes(port) is not None, 60, 0.5), run.output[-3000:]
        assert not (scenes(port) & again), "a scene of the earlier runs survived --fresh"
    finally:
        assert ctrl_c(run) == 0, run.output[-3000:]
    assert not with_config(cfg)
