"""Latency probe processes for the chaos tests (run inside a network namespace).

``python -m tests.chaos_probe ping --connect EP --key K --hz 5 --seconds 20`` puts its send time
(Unix seconds) on K with the ``control`` QoS; ``… listen --connect EP --key K --out FILE`` writes
``sent received`` per sample. Both sides are on one host, so one clock.
"""
from __future__ import annotations

import argparse
import time

from shared.wire.bus import open_session, qos_kwargs
from shared.config import load_config


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("mode", choices=["ping", "listen"])
    p.add_argument("--connect", required=True)
    p.add_argument("--key", required=True)
    p.add_argument("--hz", type=float, default=5.0)
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--qos", default="control")
    p.add_argument("--out")
    a = p.parse_args()
    with open_session(load_config(env={}).zenoh, connect=[a.connect]) as s:
        end = time.time() + a.seconds
        if a.mode == "ping":
            pub = s.declare_publisher(a.key, **qos_kwargs(a.qos))
            n = 0
            while time.time() < end:
                pub.put(repr(time.time()).encode())
                n += 1
                time.sleep(1.0 / a.hz)
            print(f"sent {n}", flush=True)
        else:
            with open(a.out, "a", buffering=1) as f:
                s.declare_subscriber(a.key, lambda smp: f.write(f"{smp.payload.to_bytes().decode()} {time.time()!r}\n"))
                print("listening", flush=True)
                while time.time() < end:
                    time.sleep(0.2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
