"""Two robots, one base: real processes over one router on loopback.

Each robot has its own id, camera and filter; the base's inbox and UI serve both. The UI says
which robot each scene comes from and each robot's status; a verdict reaches only its robot.
"""
from __future__ import annotations

import httpx
import pytest

from shared.wire.bus import wait_until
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


def test_every_robot_runs_the_trainers_latest_head(zenoh_router, tmp_path):
    """One annotation at the base: both robots' detectors apply the same head versions."""
    import re

    from shared.wire.bus import open_session, put
    from shared.config import load_config
    from shared.wire.protocol import Keys
    from tests.basestation import make_scene

    port = free_port()
    data = tmp_path / "base"
    env = {**ENV, "AIRINT__BASE__DATA_DIR": str(data), "AIRINT__TRAINER__HEAD_PERIOD_S": "1.0",
           "AIRINT__TRAINER__IDLE_AFTER_ITERS": "200"}
    procs = [Service("inbox", ["base", "inbox", "--connect", zenoh_router, "--data-dir", str(data)], env),
             Service("ui", ["ui", "--connect", zenoh_router, "--data-dir", str(data), "--port", str(port)], env),
             Service("trainer", ["base", "trainer", "--connect", zenoh_router, "--state-dir", str(tmp_path / "t")], env)]
    detectors = {r: Service(f"detector-{r}", ["robot", "detector", "--robot-id", r, "--connect", zenoh_router,
                                              "--state-dir", str(tmp_path / r)], env) for r in ROBOTS}
    procs += detectors.values()
    robot = open_session(load_config(env={}).zenoh, connect=[zenoh_router])
    try:
        api = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=5)
        scene = make_scene("ugv1", seq=1, width=320, height=240)
        assert wait_until(lambda: (put(robot, Keys().scene("ugv1", 1), scene.encode(), "scene"),
                                   (_get(api, "/api/scenes?status=pending") or {"scenes": []})["scenes"])[1], 90, 1.0)
        sid = _get(api, "/api/scenes?status=pending")["scenes"][0]["id"]
        for p in detectors.values():
            assert p.wait_for_output("; frames of", 120), p.output[-2000:]
        verdict = {"verdict": "interesting", "boxes": [{"box": [40, 40, 160, 140], "label": "starfish"}]}
        assert wait_until(lambda: api.post(f"/api/scenes/{sid}/verdict", json=verdict).status_code == 200, 30)
        for r, p in detectors.items():
            assert p.wait_for_output("head v1 applied", 120), (r, p.output[-2000:], procs[2].output[-2000:])
        trainer = procs[2]
        trainer.stop()
        last = int(re.findall(r"stopped at head version (\d+)", trainer.output)[-1])
        assert last >= 1
        for r, p in detectors.items():
            assert p.wait_for_output(f"head v{last} applied", 30), (r, last, p.output[-1500:])
    finally:
        robot.close()
        for p in reversed(procs):
            p.stop()
