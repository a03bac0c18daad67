"""Two robots, one base: real processes over one router on loopback.

Each robot has its own id, camera and filter; the base's inbox and UI serve both. The UI says
which robot each scene comes from and each robot's status; a verdict reaches only its robot.
"""
from __future__ import annotations

import httpx
import pytest

from shared.bus import wait_until
from tests.procs import Service, free_port
from tests.test_robot_zenoh import frames_dir  # noqa: F401  (fixture)

pytestmark = [pytest.mark.zenoh, pytest.mark.slow]
ROBOTS = ("ugv1", "auv2")
ENV = {"AIRINT__RUNTIME__STATUS_PERIOD_S": "0.3", "AIRINT__RUNTIME__LOG_LEVEL": "INFO"}


def start_filter(robot, endpoint, state):
    return Service(f"filter-{robot}", ["robot", "filter", "--robot-id", robot, "--connect", endpoint,
                                       "--state-dir", str(state), "--threshold-mode", "fixed", "--threshold", "0"], ENV)


def start_camera(robot, endpoint, source):
    return Service(f"camera-{robot}", ["robot", "camera", "--robot-id", robot, "--connect", endpoint,
                                       "--source", str(source), "--fps", "6", "--no-loop"], ENV)


def test_two_robots_share_one_base(zenoh_router, frames_dir, tmp_path):  # noqa: F811
    port = free_port()
    data = tmp_path / "base"
    procs = [Service("inbox", ["base", "inbox", "--connect", zenoh_router, "--data-dir", str(data)], ENV),
             Service("ui", ["ui", "--connect", zenoh_router, "--data-dir", str(data), "--port", str(port)], ENV)]
    try:
        filters = [start_filter(robot, zenoh_router, tmp_path / "robots") for robot in ROBOTS]
        procs += filters
        for f in filters:
            assert f.wait_for_output("scoring frames", 90), f.output
        procs += [start_camera(robot, zenoh_router, frames_dir) for robot in ROBOTS]
        api = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=5)
        assert wait_until(lambda: _get(api, "/api/status") is not None, 60), procs[1].output

        def by_robot():
            page = _get(api, "/api/scenes?status=all&limit=500") or {"scenes": []}
            out = {r: [] for r in ROBOTS}
            for s in page["scenes"]:
                out.setdefault(s["robot"], []).append(s)
            return out

        assert wait_until(lambda: all(len(v) >= 8 for v in by_robot().values()), 90), \
            [p.output[-1500:] for p in procs]
        scenes = by_robot()
        assert set(scenes) == set(ROBOTS)                       # nobody else's scenes
        for robot in ROBOTS:                                     # every robot's seqs, each stored once
            seqs = [s["seq"] for s in scenes[robot]]
            assert len(seqs) == len(set(seqs))

        status = _get(api, "/api/status")
        robots = {r["robot"]: r for r in status["robots"]}
        assert set(robots) >= set(ROBOTS) and all(robots[r]["online"] for r in ROBOTS), status

        target = scenes["auv2"][0]
        r = api.post(f"/api/scenes/{target['id']}/verdict", json={"verdict": "uninteresting"})
        assert r.status_code == 200, r.text
        filt = {p.name: p for p in procs}
        assert filt["filter-auv2"].wait_for_output(f"scene {target['seq']} marked uninteresting", 30), \
            filt["filter-auv2"].output[-2000:]
        assert "marked uninteresting" not in filt["filter-ugv1"].output
    finally:
        for p in reversed(procs):
            p.stop()


def _get(api, path):
    try:
        r = api.get(path)
        return r.json() if r.status_code == 200 else None
    except httpx.HTTPError:
        return None
