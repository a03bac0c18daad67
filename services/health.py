"""``airint health SERVICE``: exit 0 if that service's liveliness token is on the bus.

Used by container healthchecks: a process that runs but lost its session (or never opened one)
is not healthy, and only the bus knows that.
"""
from __future__ import annotations

from shared.wire.bus import open_session
from shared.wire.protocol import Keys


def main(cfg, service: str, timeout: float = 3.0) -> int:
    keys = Keys(cfg.bus.prefix)
    robot = cfg.bus.robot_id
    with open_session(cfg.zenoh) as session:
        replies = list(session.liveliness().get(keys.alive(robot, service), timeout=timeout))
    alive = any(r.ok is not None for r in replies)
    print(f"{keys.alive(robot, service)}: {'alive' if alive else 'not found'}")
    return 0 if alive else 1
