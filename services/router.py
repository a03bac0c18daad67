"""``airint router``: a Zenoh router in a Python process (no separate zenohd needed)."""
from __future__ import annotations

from shared.wire.bus import open_session
from services.runtime import start_service, stop_event


def main(cfg, listen: list[str] | None = None, connect: list[str] | None = None) -> int:
    log = start_service("router", cfg, uses_torch=False)
    stop = stop_event()
    listen = listen or cfg.zenoh.router_listen
    with open_session(cfg.zenoh, mode="router", listen=listen, connect=connect or []) as session:
        log.info("router %s listening on %s", session.info.zid(), ", ".join(listen))
        while not stop.wait(1.0):
            pass
    log.info("router stopped")
    return 0
