"""Chaos suite: the real base router, robot peers (filter, camera, detector), inbox and UI, the robot and base sides joined only by an
impaired link (tests/chaos_env.py), each scenario in two worlds: ``tun``, two network namespaces
joined by a TUN forwarder that drops and delays real IP packets (needs root), and ``relay``, the
same processes on loopback joined by the TCP relay (no root: it blacks out, resets, delays and
limits the rate; loss becomes retransmission stalls), so a non-root run still proves recovery.

Each scenario asserts the link promises with exact counts from the robot's outbox database and the
base store, and writes its figures to test-artifacts/chaos-report.json.
"""
from __future__ import annotations

import json
import os
import shutil
import sqlite3
import time

import pytest

from services.link.emulator import LinkSettings, parse_schedule
from tests.chaos_env import ROBOT, RelayWorld, World, latency_samples, make_frames, wait_for, write_report
from tests.chaos_helpers import percentiles

pytestmark = [pytest.mark.chaos, pytest.mark.slow]
NEEDS_ROOT = [pytest.mark.skipif(os.geteuid() != 0, reason="the tun world needs root: network namespaces, TUN devices"),
              pytest.mark.skipif(not os.path.exists("/dev/net/tun") or shutil.which("ip") is None,
                                 reason="the tun world needs /dev/net/tun and iproute2")]


def report(w: World, scenario: str, result: dict) -> None:
    """The scenario's figures in test-artifacts/chaos-report.json, one entry per world."""
    write_report(f"{scenario} ({w.kind})", {"world": w.kind, **result})


@pytest.fixture(params=[pytest.param("tun", marks=NEEDS_ROOT), "relay"])
def world_factory(request, tmp_path):
    worlds: list[World] = []
    kind = World if request.param == "tun" else RelayWorld

    def make(**kw) -> World:
        w = kind(tmp_path / f"w{len(worlds)}", **kw)
        worlds.append(w)
        return w

    yield make
    for w in worlds:
        w.close()
    for w in worlds:                      # keep the logs of a failed run where CI can find them
        dest = os.path.join(os.path.dirname(__file__), "..", "test-artifacts", "chaos-logs")
        os.makedirs(dest, exist_ok=True)
        for f in (w.logs).glob("*.log"):
            shutil.copy(f, os.path.join(dest, f"{w.tmp.parent.name}-{f.name}"))


def delivery_facts(w: World) -> dict:
    """The counts every scenario asserts on."""
    ob = w.outbox()
    c = ob["counters"]
    rows = w.base_scenes()
    seqs = [r["seq"] for r in rows]
    return {"selected": c.get("selected", 0), "evicted": c.get("evicted", 0), "sent": c.get("sent", 0),
            "resent": c.get("resent", 0), "acked": c.get("acked", 0), "feedback_applied": c.get("feedback_applied", 0),
            "waiting": len(ob["waiting"]), "delivered": len(set(seqs)), "base_rows": len(rows),
            "duplicate_rows": len(seqs) - len(set(seqs)), "copies_received": sum(r["copies"] for r in rows)}


def drained(f: dict) -> bool:
    return f["selected"] > 0 and f["waiting"] == 0 and f["delivered"] == f["selected"] - f["evicted"]


def settle(w: World, timeout: float, quiet_s: float = 3.0) -> tuple[bool, dict]:
    """Wait until the outbox is drained and the filter has selected nothing new for ``quiet_s``;
    (whether it did, the facts of that moment).

    After the camera stops, the filter still scores the frames already on their way to it: a
    scene selected from one of them, seen after a momentary drain, once failed scenario 4 with
    ``waiting == 1`` (clean-clone run 4 of 5, 2026-12-18; the filter's log showed it acked before
    the filter stopped). The facts asserted are therefore taken at a settled moment, not after it.
    """
    deadline = time.monotonic() + timeout
    quiet_from, selected = None, None
    while time.monotonic() < deadline:
        try:
            f = delivery_facts(w)
        except (sqlite3.Error, OSError):     # a store being written: ask again
            time.sleep(0.2)
            continue
        now = time.monotonic()
        if not drained(f):
            quiet_from = None
        elif quiet_from is None or f["selected"] != selected:
            quiet_from, selected = now, f["selected"]
        elif now - quiet_from >= quiet_s:
            return True, f
        time.sleep(0.2)
    return False, delivery_facts(w)


def shown(w: World, result: dict, services: tuple[str, ...] = ("filter", "inbox")) -> str:
    """An assertion message CI prints whole: the figures, and the last link events each robot and
    base service logged (a dict message is cut to 240 characters, and CI keeps no artifacts)."""
    lines = [json.dumps(result, sort_keys=True, default=str)]
    for name in services:
        proc = w.procs.get(name)
        if proc is None:
            continue
        events = [ln.rstrip() for ln in proc.lines if "WARNING" in ln or "ERROR" in ln or "link guard" in ln
                  or "reachable" in ln or "stopped" in ln]
        lines += [f"{name}, last of {len(events)} link events:", *events[-12:]]
    return "\n".join(lines)


def assert_delivery(f: dict) -> None:
    assert f["waiting"] == 0, f                                        # nothing left on the robot
    assert f["delivered"] == f["selected"] - f["evicted"], f          # every scene not evicted arrived
    assert f["duplicate_rows"] == 0 and f["base_rows"] == f["delivered"], f   # stored once each
    assert f["acked"] == f["delivered"], f                             # dropped from the outbox only on its ack


def links_up(w: World) -> int:
    """How many robot peers the base router has seen link up so far (its log)."""
    return w.procs["base-router"].output.count("link up: peer")


def arrival_order_after(w: World, t: float) -> list[float]:
    return [r["score"] for r in w.base_scenes() if r["received"] >= t]


def test_blackout_during_a_burst(world_factory, tmp_path):
    """Scenario 2: 10 s blackhole in the middle of a burst of interesting scenes (outbox overflows)."""
    frames = make_frames(tmp_path / "frames", 60, seed=2)
    w = world_factory(outbox={"max_count": 10, "in_flight": 4})
    w.start_inbox()
    w.start_filter()
    w.start_camera(frames, fps=5)                   # 12 s of frames, every one selected (threshold 0)
    t_start = time.time()
    assert wait_for(lambda: delivery_facts(w)["delivered"] >= 8, 60), delivery_facts(w)
    before = delivery_facts(w)
    w.control.set({"up": False})
    t_down = time.time()
    time.sleep(10.0)
    during = delivery_facts(w)
    links_before = links_up(w)                                         # the 3-s lease has ended them by now
    assert wait_for(lambda: not w.procs["camera"].alive(), 60)        # the burst is over, outbox full
    w.control.set({"up": True})
    t_up = time.time()
    assert wait_for(lambda: links_up(w) > links_before, 30), w.procs["base-router"].output
    t_link = time.time()
    ok = wait_for(lambda: drained(delivery_facts(w)), 90)
    t_drained = time.time()
    settled_ok, f = settle(w, 30)
    ok = ok and settled_ok
    order = arrival_order_after(w, t_up)
    first_after = min((r["received"] for r in w.base_scenes() if r["received"] >= t_up), default=None)
    result = {**f, "outage_s": round(t_up - t_down, 2), "delivered_before_outage": before["delivered"],
              "delivered_during_outage": during["delivered"] - before["delivered"],
              "link_back_after_s": round(t_link - t_up, 2),
              "first_scene_after_restore_s": round(first_after - t_up, 2) if first_after else None,
              "drained_after_restore_s": round(t_drained - t_up, 2),
              "scores_after_restore": [round(s, 4) for s in order],
              "descending_after_restore": order == sorted(order, reverse=True),
              "router_logs": [l.strip() for l in w.procs["base-router"].lines if "link" in l][-12:],
              "elapsed_s": round(time.time() - t_start, 1)}
    report(w, "2_blackout_10s_burst", result)
    assert ok, shown(w, result)
    assert_delivery(f)
    assert f["evicted"] > 0, f                                         # it did overflow
    assert during["delivered"] == before["delivered"] or during["delivered"] - before["delivered"] <= 4, result
    assert order, result
    # the best first after the outage (the filter re-sends at once, best first, when the base inbox's
    # liveliness token reappears: Outbox.resend_now; docs/link.md, "Known gaps")
    assert result["descending_after_restore"], result


def post_verdicts(w: World, scenes: list[dict], posted: list[str]) -> None:
    """"Uninteresting" through the UI (inside the base netns) for scenes not yet judged."""
    for r in scenes:
        vid = f"v{r['seq']}"
        if vid in posted:
            continue
        out = w.ui_call("POST", f"/api/scenes/{r['id']}/verdict", {"verdict": "uninteresting", "id": vid})
        if out is not None:
            posted.append(vid)


def test_filter_killed_with_scenes_in_its_outbox(world_factory, tmp_path):
    """Scenario 5: the filter is SIGKILLed while its outbox holds scenes the link could not carry, and
    restarted while the link is still down: the new peer must find the base by itself when it returns."""
    frames = make_frames(tmp_path / "frames", 40, seed=5)
    w = world_factory(outbox={"max_count": 100})
    w.start_inbox()
    filt = w.start_filter()
    w.start_camera(frames, fps=5)
    assert wait_for(lambda: delivery_facts(w)["delivered"] >= 5, 60), delivery_facts(w)
    w.control.set({"up": False})
    assert wait_for(lambda: not w.procs["camera"].alive(), 60)
    time.sleep(1.0)
    before = delivery_facts(w)
    filt.kill()                                                        # SIGKILL: no clean shutdown
    filt = w.start_filter()                                            # the link still down
    assert f"outbox holds {before['waiting']} scenes" in filt.output, (before, filt.output)
    w.control.set({"up": True})
    t_up = time.time()
    ok = wait_for(lambda: drained(delivery_facts(w)), 90)
    drained_s = round(time.time() - t_up, 1)
    settled_ok, f = settle(w, 30)
    ok = ok and settled_ok
    result = {**f, "waiting_at_kill": before["waiting"], "selected_at_kill": before["selected"],
              "delivered_at_kill": before["delivered"], "drained_after_restore_s": drained_s}
    report(w, "5_filter_killed_with_outbox", result)
    assert ok, shown(w, result)
    assert before["waiting"] > 0 and f["selected"] == before["selected"], result   # counters survived the kill
    assert_delivery(f)


def test_flapping_link_with_verdicts(world_factory, tmp_path):
    """Scenario 3: 2 s down / 2 s up x 10 while scenes stream and the operator judges them."""
    frames = make_frames(tmp_path / "frames", 300, seed=3)
    w = world_factory(outbox={"max_count": 200})
    w.start_inbox()
    w.start_ui()
    w.start_filter()
    w.start_camera(frames, fps=4)
    assert wait_for(lambda: delivery_facts(w)["delivered"] >= 3, 60), delivery_facts(w)
    steps = parse_schedule({"flap": {"down_s": 2, "up_s": 2, "count": 10}})
    w.control.start_schedule(steps)
    t0 = time.time()
    posted: list[str] = []
    while time.time() - t0 < steps[-1].at_s + 0.5:
        post_verdicts(w, w.base_scenes()[:60], posted)                # some during outages: published into nothing
        time.sleep(1.0)
    w.procs["camera"].stop()
    t_end = time.time()
    selected_flapping = delivery_facts(w)["selected"]
    drained_ok = wait_for(lambda: drained(delivery_facts(w)), 90)
    t_drained = time.time()
    post_verdicts(w, w.base_scenes()[:60], posted)
    applied_ok = wait_for(lambda: delivery_facts(w)["feedback_applied"] == len(posted), 30)
    settled_ok, f = settle(w, 30)
    ok = drained_ok and settled_ok
    applied = w.outbox()["applied_feedback"]
    result = {**f, "flaps": 10, "down_s": 2, "up_s": 2, "verdicts_posted": len(posted),
              "verdicts_applied": f["feedback_applied"], "verdict_ids_applied_once": len(applied) == len(set(applied)),
              "verdicts_applied_in_order": applied == [v for v in posted if v in applied],
              "link_lost_logged": w.procs["base-router"].output.count("link lost"),
              "drained_after_flapping_s": round(t_drained - t_end, 1)}
    result["selected_during_flapping"] = selected_flapping
    result["ui_redeliveries_logged"] = w.procs["ui"].output.count("appeared: sent")
    result["verdicts_acked_at_base"] = w.feedback_acked()
    report(w, "3_flapping_2s_x10", result)
    assert ok, shown(w, result)
    assert_delivery(f)
    assert posted and result["verdict_ids_applied_once"], result
    # Feedback is acked (feedback-ack) and the UI re-sends every unacked verdict each second; the
    # filter applies fseq n only after n - 1: every verdict once, in posting order (docs/protocol.md).
    assert applied_ok, result
    assert result["verdicts_applied_in_order"], result


def test_a_reset_of_every_connection_mid_traffic(world_factory, tmp_path):
    """Scenario 6: every TCP connection of the link cut at once (an access point rebooting, a NAT
    rebinding) while scenes stream and verdicts are posted: both directions must work again within
    10 s, scenes robot -> base (stored) and verdicts base -> robot (applied), then everything once."""
    frames = make_frames(tmp_path / "frames", 300, seed=7)
    w = world_factory(outbox={"max_count": 200})
    w.start_inbox()
    w.start_ui()
    w.start_filter()
    w.start_camera(frames, fps=4)
    assert wait_for(lambda: delivery_facts(w)["delivered"] >= 5, 60), delivery_facts(w)
    posted: list[str] = []
    post_verdicts(w, w.base_scenes()[:3], posted)
    assert wait_for(lambda: delivery_facts(w)["feedback_applied"] == len(posted), 20), delivery_facts(w)
    w.control.reset()
    t_reset = time.time()
    delivered_at_reset = delivery_facts(w)["delivered"]
    scenes_ok = wait_for(lambda: delivery_facts(w)["delivered"] > delivered_at_reset + 2, 10)
    t_scenes = time.time()
    post_verdicts(w, w.base_scenes()[3:6], posted)   # judged after the reset: they must reach the robot
    t_posted = time.time()
    verdicts_ok = wait_for(lambda: delivery_facts(w)["feedback_applied"] == len(posted), 10)
    t_verdicts = time.time()
    w.procs["camera"].stop()
    ok, f = settle(w, 90)
    applied = w.outbox()["applied_feedback"]
    result = {**f, "scenes_again_after_reset_s": round(t_scenes - t_reset, 2) if scenes_ok else None,
              "verdicts_posted": len(posted), "verdicts_applied_after_s": round(t_verdicts - t_posted, 2)
              if verdicts_ok else None,
              "verdicts_applied_in_order": applied == [v for v in posted if v in applied],
              "router_logs": [l.strip() for l in w.procs["base-router"].lines if "link" in l][-14:]}
    report(w, "6_reset_mid_traffic", result)
    assert scenes_ok and verdicts_ok, result                          # both directions within 10 s
    assert ok, shown(w, result)
    assert_delivery(f)
    assert f["feedback_applied"] == len(posted) and len(applied) == len(set(applied)), result
    assert result["verdicts_applied_in_order"], result


def test_loss_delay_rate_and_control_latency(world_factory, tmp_path):
    """Scenario 1: a saturated 1 Mbit link (control-message latency), then 30 % loss + 100 ms each way,
    with the guarantees asserted while the loss is on: scenes keep arriving, each stored once, none
    acked that the base lacks, and the operator's verdicts posted meanwhile are applied once each,
    in posting order, before the loss is cleared."""
    frames = make_frames(tmp_path / "frames", 400, seed=1, size=(320, 320))
    w = world_factory(settings=LinkSettings(rate_kbit=1000), outbox={"max_count": 200, "in_flight": 4})
    w.start_inbox()
    w.start_ui()
    w.start_filter()
    w.start_camera(frames, fps=6, loop=True)
    assert wait_for(lambda: delivery_facts(w)["delivered"] >= 3, 60), delivery_facts(w)
    phase_a, phase_b = SATURATED_S, LOSSY_S
    out_up, out_down = w.tmp / "lat-up.txt", w.tmp / "lat-down.txt"
    total = phase_a + phase_b + 5
    w.start("listen-up", "base", "tests.chaos_probe", ["listen", "--connect", w.base_router, "--key", "probe/up",
                                                      "--out", str(out_up), "--seconds", str(total + 10)])
    w.start("listen-down", "robot", "tests.chaos_probe", ["listen", *w.probe_peer(), "--key", "probe/down",
                                                         "--out", str(out_down), "--seconds", str(total + 10)])
    assert w.procs["listen-up"].wait_for_output("listening", 30) and w.procs["listen-down"].wait_for_output("listening", 30)
    time.sleep(2.0)
    w.start("ping-up", "robot", "tests.chaos_probe", ["ping", *w.probe_peer(), "--key", "probe/up",
                                                     "--seconds", str(total)])
    w.start("ping-down", "base", "tests.chaos_probe", ["ping", "--connect", w.base_router, "--key", "probe/down",
                                                      "--seconds", str(total)])
    t_a = time.time() + 3.0                        # after the probes' own start
    a_start = delivery_facts(w)
    time.sleep(phase_a + 3.0)
    a_end = delivery_facts(w)
    t_b = time.time()
    w.control.set({"loss_pct": 30, "delay_ms": 100})
    posted: list[str] = []
    while time.time() - t_b < phase_b:            # the operator judges what has arrived, every second
        if time.time() - t_b < phase_b - LOSSY_SETTLE_S:
            post_verdicts(w, w.base_scenes()[:40], posted)
        time.sleep(1.0)
    # still lossy: every verdict posted is applied before the loss is cleared (bounded)
    applied_lossy_ok = wait_for(lambda: delivery_facts(w)["feedback_applied"] == len(posted), LOSSY_SETTLE_S)
    b_end = delivery_facts(w)
    applied_lossy = w.outbox()["applied_feedback"]
    t_b_end = time.time()
    w.procs["camera"].stop()
    w.control.set({"loss_pct": 0, "delay_ms": 0, "rate_kbit": 0})
    ok, f = settle(w, 120)
    up_s, down_s = latency_samples(out_up), latency_samples(out_down)

    def lat(samples, lo, hi):
        return percentiles([x for sent, x in samples if lo <= sent < hi])

    result = {**f, "saturated_s": phase_a, "lossy_s": phase_b, "link": "1000 kbit/s; then +30 % loss +100 ms each way",
              "scenes_delivered_saturated": a_end["delivered"] - a_start["delivered"],
              "scenes_delivered_lossy": b_end["delivered"] - a_end["delivered"],
              "scene_kbit_s_saturated": round(kbit(w, t_a, t_b), 1), "scene_kbit_s_lossy": round(kbit(w, t_b, t_b_end), 1),
              "control_latency_saturated_robot_to_base": lat(up_s, t_a, t_b),
              "control_latency_saturated_base_to_robot": lat(down_s, t_a, t_b),
              "control_latency_lossy_robot_to_base": lat(up_s, t_b + 2, t_b_end),
              "control_latency_lossy_base_to_robot": lat(down_s, t_b + 2, t_b_end),
              "during_loss": {**b_end, "verdicts_posted": len(posted), "verdicts_applied": len(applied_lossy),
                              "verdict_ids_applied_once": len(applied_lossy) == len(set(applied_lossy)),
                              "verdicts_applied_in_order": applied_lossy == [v for v in posted if v in applied_lossy],
                              "all_applied_before_the_loss_cleared": applied_lossy_ok},
              "forwarder": {k: v for k, v in w.control.status().items() if k in ("counters", "tail_dropped")},
              "link_lost_logged": w.procs["base-router"].output.count("link lost")}
    report(w, "1_loss30_delay100_1mbit", result)
    # while the loss was on
    lossy = result["during_loss"]
    assert result["scenes_delivered_lossy"] >= 1, result                       # scenes flow through the loss
    assert lossy["duplicate_rows"] == 0 and lossy["base_rows"] == lossy["delivered"], result   # stored once each
    assert lossy["acked"] <= lossy["delivered"], result                        # nothing acked that is not stored
    assert posted and lossy["all_applied_before_the_loss_cleared"], result
    assert lossy["verdict_ids_applied_once"] and lossy["verdicts_applied_in_order"], result
    assert result["control_latency_lossy_robot_to_base"]["n"] > 0, result
    # and after it
    assert ok, shown(w, result)
    assert_delivery(f)
    sat = result["control_latency_saturated_robot_to_base"]
    assert sat["n"] >= phase_a * 4 and sat["p99"] <= 0.5, result       # control overtakes bulk
    assert result["control_latency_saturated_base_to_robot"]["p99"] <= 0.5, result


SATURATED_S = float(os.environ.get("AIRINT_CHAOS_SATURATED_S", "20"))
LOSSY_S = float(os.environ.get("AIRINT_CHAOS_LOSSY_S", "60"))
LOSSY_SETTLE_S = 20.0   # verdicts stop this long before the lossy phase ends; they must be applied within it


def kbit(w: World, t0: float, t1: float) -> float:
    """Scene JPEG throughput over [t0, t1) from the base store's files (kbit/s)."""
    from services.base.store import DB_NAME
    import sqlite3
    db = sqlite3.connect(f"file:{w.data / DB_NAME}?mode=ro", uri=True)
    try:
        images = [r[0] for r in db.execute("SELECT image FROM scenes WHERE robot = ? AND received >= ? AND received < ?",
                                           (ROBOT, t0, t1))]
    finally:
        db.close()
    total = sum((w.data / i).stat().st_size for i in images if (w.data / i).exists())
    return total * 8 / 1000 / max(t1 - t0, 1e-6)


def test_inbox_and_ui_killed_and_restarted(world_factory, tmp_path):
    """Scenario 4 (inbox + UI part): both SIGKILLed mid-traffic and restarted; verdicts before and after."""
    frames = make_frames(tmp_path / "frames", 300, seed=4)
    w = world_factory(outbox={"max_count": 200})
    w.start_inbox()
    w.start_ui()
    w.start_filter()
    w.start_camera(frames, fps=4)
    assert wait_for(lambda: delivery_facts(w)["delivered"] >= 6, 60), delivery_facts(w)
    posted: list[str] = []
    post_verdicts(w, w.base_scenes()[:4], posted)
    w.procs["inbox"].kill()
    w.procs["ui"].kill()
    t_kill = time.time()
    at_kill = delivery_facts(w)
    time.sleep(5.0)                                                    # the robot keeps selecting, nobody acks
    during = delivery_facts(w)
    w.start_inbox()
    w.start_ui()
    t_back = time.time()
    assert wait_for(lambda: delivery_facts(w)["delivered"] > during["delivered"] + 3, 60), delivery_facts(w)
    post_verdicts(w, w.base_scenes()[:12], posted)
    time.sleep(4.0)
    w.procs["camera"].stop()
    drained_ok, _ = settle(w, 90)
    applied_ok = wait_for(lambda: delivery_facts(w)["feedback_applied"] == len(posted), 60)
    settled_ok, f = settle(w, 30)
    ok = drained_ok and settled_ok
    applied = w.outbox()["applied_feedback"]
    result = {**f, "delivered_at_kill": at_kill["delivered"], "selected_while_base_down": during["selected"] - at_kill["selected"],
              "base_down_s": round(t_back - t_kill, 1), "verdicts_posted": len(posted),
              "verdicts_applied": f["feedback_applied"], "verdict_ids_applied_once": len(applied) == len(set(applied)),
              "verdicts_applied_in_order": applied == [v for v in posted if v in applied]}
    report(w, "4_inbox_ui_killed", result)
    assert ok and applied_ok, shown(w, result)
    assert_delivery(f)
    assert result["selected_while_base_down"] > 0 and result["verdict_ids_applied_once"], result
    assert result["verdicts_applied_in_order"], result


def robot_status(w: World, robot: str, service: str) -> dict:
    import json
    import sqlite3

    from services.base.store import DB_NAME
    db = sqlite3.connect(f"file:{w.data / DB_NAME}?mode=ro", uri=True, timeout=10)
    try:
        row = db.execute("SELECT counters, received FROM robot_status WHERE robot = ? AND service = ?",
                         (robot, service)).fetchone()
    except sqlite3.OperationalError:
        row = None
    finally:
        db.close()
    return {**json.loads(row[0]), "_received": row[1]} if row else {}


def versions(w: World) -> tuple[int, int]:
    """(the trainer's latest head version, the head version the robot's detector runs), as the base sees them."""
    return (int(robot_status(w, "base", "trainer").get("head_version", -1)),
            int(robot_status(w, ROBOT, "detector").get("head_version", -1)))


def annotate(w: World, scene: dict, label: str, aid: str) -> bool:
    box = [40, 40, 200, 180]
    return w.ui_call("POST", f"/api/scenes/{scene['id']}/verdict",
                     {"verdict": "interesting", "boxes": [{"box": box, "label": label}], "id": aid}, 30) is not None


def test_heads_reach_the_robot_after_an_outage_and_a_trainer_restart(world_factory, tmp_path):
    """Scenario 4 (trainer part) + weights: the robot runs the trainer's latest head within 10 s of the link's return."""
    frames = make_frames(tmp_path / "frames", 200, seed=6, size=(320, 320))
    w = world_factory(outbox={"max_count": 200})
    w.env["AIRINT__BASE__DATA_DIR"] = f'"{w.data}"'
    w.env["AIRINT__TRAINER__HEAD_PERIOD_S"] = "3.0"
    w.start_inbox()
    w.start_ui()
    trainer_args = ["base", "trainer", "--connect", w.base_router, "--state-dir", str(w.tmp / "trainer-state")]
    trainer = w.start("trainer", "base", "cli", trainer_args)
    w.start_filter()
    det = w.start("detector", "robot", "cli",
                  ["robot", "detector", *w.robot_bus(), "--state-dir", str(w.state)])
    assert trainer.wait_for_output("listening on", 180), trainer.output
    assert det.wait_for_output("head from", 180), det.output
    w.start_camera(frames, fps=2, loop=True)
    assert wait_for(lambda: len(w.base_scenes()) >= 3, 90), delivery_facts(w)
    scenes = w.base_scenes()
    assert annotate(w, scenes[0], "crab", "a-crab")
    assert wait_for(lambda: min(versions(w)) >= 1, 90), (versions(w), trainer.output[-2000:], det.output[-2000:])
    # outage: a new class is taught meanwhile; the trainer publishes into the dead link
    w.control.set({"up": False})
    t_down = time.time()
    # a head the trainer published just before the cut may still cross it (seen: applied 0.2 s after it), and the
    # base's view of the trainer lags by a status period: only heads newer than the one it shows 1.5 s after the
    # cut were surely put into the dead link, so only they can time the link's return
    time.sleep(1.5)
    v_cut = versions(w)[0]
    assert annotate(w, scenes[1], "diver", "a-diver")
    assert wait_for(lambda: versions(w)[0] > max(v_cut, 1), 60), (v_cut, versions(w))
    time.sleep(max(0.0, 8.0 - (time.time() - t_down)))
    trainer_at_up = versions(w)[0]
    w.control.set({"up": True})
    t_up = time.time()
    caught_up = wait_for(lambda: versions(w)[1] >= trainer_at_up, 30)
    t_caught = time.time()
    # when the detector applied the head it runs (its own clock, the same host's): the base only sees
    # it with its next status (0.5 s) and this poll (0.2 s); a head applied later still only overestimates
    applied_at = float(robot_status(w, ROBOT, "detector").get("head_applied_at", 0.0))
    # the trainer is killed and restarted: its version goes on, and the robot follows again
    trainer.kill()
    before_kill = versions(w)
    trainer = w.start("trainer", "base", "cli", trainer_args)
    assert trainer.wait_for_output("listening on", 180), trainer.output
    assert annotate(w, scenes[2], "anchor", "a-anchor")
    t_restart = time.time()
    assert wait_for(lambda: "published (new class" in trainer.output, 90), trainer.output[-2000:]  # its first head
    target = max(versions(w)[0], before_kill[0] + 1)
    after_ok = wait_for(lambda: versions(w)[1] >= target, 60)
    t_after = time.time()
    result = {"outage_s": round(t_up - t_down, 1), "trainer_version_at_restore": trainer_at_up,
              "robot_caught_up_after_restore_s": round(applied_at - t_up, 2) if caught_up else None,
              "base_saw_it_after_restore_s": round(t_caught - t_up, 2) if caught_up else None,
              "versions_before_trainer_kill": before_kill, "trainer_imprint_after_restart_version": target,
              "robot_reached_it_after_s": round(t_after - t_restart, 2) if after_ok else None,
              "versions_at_end": versions(w),
              "trainer_restored_log": [l.strip() for l in trainer.lines if "restored" in l],
              "base_router_log": [l.strip() for l in w.procs["base-router"].lines if "link" in l][-6:],
              "heads_applied_log": [l.strip() for l in det.lines if "applied" in l][-8:],
              "measured_by": "head_applied_at in the detector's status (robot clock) - the link's return; "
                             "base_saw_it: when the base inbox had stored that status (period 0.5 s)"}
    report(w, "4b_trainer_heads_outage_restart", result)
    assert caught_up and after_ok, result
    # the weights guarantee (issue 17; docs/link.md): the latest head runs on the robot within 10 s of
    # the link's return (5 s is the stretch goal: `robot_caught_up_after_restore_s` in the report). The head was put into the dead link, so
    # it cannot have been applied before the return: a missing head_applied_at fails here too.
    assert t_up < applied_at <= t_up + 10.0, result
