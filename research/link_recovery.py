"""Research probe: how often two bare zenoh routers route again after a link fault, by topology.

Not part of the product (docs/link.md, "Why the watchdog": the rates behind it). Each run builds
the product's two routers *without* the robot router's watchdog (``tests.chaos_helpers.TwoRouters``:
``services.link.topology``'s exact router configs, in this process, joined by the TCP relay on
loopback), waits until a counter published on the robot side every 50 ms (control QoS) reaches a
subscriber on the base side and one published on the base side reaches the robot side, lets them
flow ``--warmup`` seconds, applies one fault and measures when each counter arrives again after
the link's return. A run in which either
direction stays silent for ``--give-up`` seconds after the return counts as *stuck*: the state the
watchdog exists to repair.

Faults (the chaos suite's profiles): ``blackout`` (the link down for 6 s, longer than the 3-s lease),
``flapping`` (2 s down / 2 s up, 5 times; measured from the last return), ``reset`` (every TCP
connection cut at once).
Topologies: ``bands`` (one link per priority band, the product's default) and ``one-link``.

    .venv/bin/python -m research.link_recovery --runs 20 --json bench/link_recovery/runs.json

It needs no root (the relay is user space). Figures are this machine's, loopback; the relay cannot
drop packets, so loss is not among the faults.
"""
from __future__ import annotations

import argparse
import json
import statistics
import threading
import time
from pathlib import Path

FAULTS = ("blackout", "flapping", "reset")
TOPOLOGIES = {"bands": ("0-3", "4-7"), "one-link": ()}


class Counters:
    """A counter each way every 50 ms; the arrival times per direction."""

    def __init__(self, routers):
        from shared.config import load_config
        from shared.wire.bus import open_session, qos_kwargs

        zcfg = load_config(env={}).zenoh
        self.robot = open_session(zcfg, connect=[routers.robot_endpoint])
        self.base = open_session(zcfg, connect=[routers.base_endpoint])
        self.got = {"up": [], "down": []}
        self.subs = [self.base.declare_subscriber("probe/up", lambda s: self.got["up"].append(time.monotonic())),
                     self.robot.declare_subscriber("probe/down", lambda s: self.got["down"].append(time.monotonic()))]
        self.stop = threading.Event()
        self.kw = qos_kwargs("control")
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.stop.is_set():
            for session, key in ((self.robot, "probe/up"), (self.base, "probe/down")):
                try:
                    session.put(key, b"1", **self.kw)
                except Exception:  # closing
                    return
            time.sleep(0.05)

    def first_since(self, direction: str, t: float) -> float | None:
        return next((g for g in self.got[direction] if g > t), None)

    def both_since(self, t: float) -> float | None:
        """When both directions had a message after ``t`` (monotonic), or None."""
        firsts = [self.first_since(d, t) for d in ("up", "down")]
        return None if None in firsts else max(firsts)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(2)
        for s in self.subs:
            s.undeclare()
        self.robot.close()
        self.base.close()


def wait(pred, timeout: float, period: float = 0.05):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(period)
    return None


def one_run(topology: str, fault: str, give_up_s: float, warmup_s: float = 3.0) -> dict:
    from tests.chaos_helpers import TwoRouters

    routers = TwoRouters(bands=TOPOLOGIES[topology])
    counters = None
    try:
        counters = Counters(routers)
        t0 = time.monotonic()
        if wait(lambda: counters.both_since(t0), 15.0) is None:
            return {"topology": topology, "fault": fault, "result": "never-routed", "recovered_s": None}
        time.sleep(warmup_s)   # both ways flowing this long before the fault
        control = routers.relay.control
        if fault == "blackout":
            control.set({"up": False})
            time.sleep(6.0)
            control.set({"up": True})
        elif fault == "flapping":       # measured from the last return
            for i in range(5):
                if i:
                    time.sleep(2.0)
                control.set({"up": False})
                time.sleep(2.0)
                control.set({"up": True})
        else:
            control.reset()
        t_back = time.monotonic()
        at = wait(lambda: counters.both_since(t_back), give_up_s)
        each = {d: counters.first_since(d, t_back) for d in ("up", "down")}
        return {"topology": topology, "fault": fault, "result": "stuck" if at is None else "recovered",
                "recovered_s": None if at is None else round(at - t_back, 3),
                **{f"{d}_again_s": None if v is None else round(v - t_back, 3) for d, v in each.items()}}
    finally:
        if counters is not None:
            counters.close()
        routers.close()


def summarise(runs: list[dict]) -> list[dict]:
    rows = []
    for topology in TOPOLOGIES:
        for fault in FAULTS:
            rs = [r for r in runs if r["topology"] == topology and r["fault"] == fault]
            if not rs:
                continue
            ok = sorted(r["recovered_s"] for r in rs if r["result"] == "recovered")
            rows.append({"topology": topology, "fault": fault, "runs": len(rs), "recovered": len(ok),
                         "stuck": sum(r["result"] == "stuck" for r in rs),
                         "never_routed": sum(r["result"] == "never-routed" for r in rs),
                         "recovered_p50_s": round(statistics.median(ok), 2) if ok else None,
                         "recovered_max_s": round(ok[-1], 2) if ok else None})
    return rows


def markdown(rows: list[dict], give_up_s: float) -> str:
    lines = [f"| topology | fault | runs | routed again | stuck ({give_up_s:g} s) | never routed at start "
             "| recovery p50 / max (s) |", "|---|---|---:|---:|---:|---:|---|"]
    for r in rows:
        rec = "–" if r["recovered_p50_s"] is None else f"{r['recovered_p50_s']:.2f} / {r['recovered_max_s']:.2f}"
        lines.append(f"| {r['topology']} | {r['fault']} | {r['runs']} | {r['recovered']} | {r['stuck']} "
                     f"| {r['never_routed']} | {rec} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    from shared.logs import setup_logging

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=20, help="runs per topology and fault")
    ap.add_argument("--faults", nargs="+", choices=FAULTS, default=list(FAULTS))
    ap.add_argument("--topologies", nargs="+", choices=list(TOPOLOGIES), default=list(TOPOLOGIES))
    ap.add_argument("--give-up", type=float, default=15.0, help="seconds after the return that count as stuck")
    ap.add_argument("--warmup", type=float, default=3.0,
                    help="seconds of traffic both ways before the fault (0: at the first message each way)")
    ap.add_argument("--json", help="write every run and the summary here")
    args = ap.parse_args(argv)
    setup_logging("link-recovery", "WARNING")
    runs: list[dict] = []
    started = time.time()
    for i in range(args.runs):           # interleaved, so a slow spell of the machine hits every cell
        for topology in args.topologies:
            for fault in args.faults:
                r = one_run(topology, fault, args.give_up, args.warmup)
                runs.append({"run": i, **r})
                print(f"run {i + 1}/{args.runs} {topology:8s} {fault:8s} {r['result']:12s} {r['recovered_s']}",
                      flush=True)
                if args.json:   # as it goes: an interrupted study keeps what it measured
                    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
                    Path(args.json).write_text(json.dumps({"give_up_s": args.give_up, "warmup_s": args.warmup, "runs": runs,
                                                           "summary": summarise(runs)}, indent=1))
    print(markdown(summarise(runs), args.give_up))
    print(f"{len(runs)} runs in {time.time() - started:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
