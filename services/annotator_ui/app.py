"""``airint ui``: the operator's page and its REST API at http://127.0.0.1:8000 (FastAPI + uvicorn).

The page (``static/``, plain HTML/JS/CSS) shows the next pending scene; N sends "uninteresting"
to its robot, I draws boxes for the trainer. The API reads and writes the same database as the
inbox (``[base] data_dir``); new scenes reach the page over a WebSocket fed by polling it. This
process has its own Zenoh session to publish Feedback and Annotations (``publisher.py``).
Documentation of the API: http://127.0.0.1:8000/docs (and docs/ui.md).
"""
from __future__ import annotations

import logging
import math

import uvicorn
from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles

from shared.wire.bus import open_session
from shared.wire.protocol import Keys
from services.annotator_ui.links import LinkTarget, parse_link_controls
from services.annotator_ui.links import router as links_router
from services.annotator_ui.publisher import FeedbackSync, Publisher, Redelivery, ZenohPublisher
from services.annotator_ui.routers import ROUTERS, STATIC, LiveSettings
from services.base.store import Store
from services.runtime import start_service, stop_event

log = logging.getLogger("ui")

DESCRIPTION = """The base station of AirInteraction: robots' interesting scenes wait here for the
operator's verdict. `uninteresting` goes back to the robot as Feedback; `interesting` with boxes
goes to the trainer as an Annotation on `airint/base/annotation`. Live updates: WebSocket `/ws`
(see docs/ui.md). All coordinates are the image's own pixels, `[x1, y1, x2, y2]`."""


def json_safe(value):
    """NaN and infinities (which Python's JSON parser accepts) as strings, so an error can echo them."""
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    return value


async def validation_error(_request: Request, exc: RequestValidationError) -> JSONResponse:
    """FastAPI's 422 (``detail[].loc`` names the field), safe for any input the request held."""
    return JSONResponse(status_code=422, content={"detail": json_safe(jsonable_encoder(exc.errors()))})


def create_app(store: Store, publisher: Publisher, settings: LiveSettings | None = None,
               links: list[LinkTarget] | None = None) -> FastAPI:
    """The FastAPI app on ``store`` and ``publisher`` (tests pass a recorder as publisher);
    ``links``: the link emulators' control APIs the link panel drives (``ui.link_controls``)."""
    app = FastAPI(title="AirInteraction base station", version="1", description=DESCRIPTION)
    app.state.store, app.state.publisher = store, publisher
    app.state.settings = settings or LiveSettings()
    app.state.links = list(links or [])
    app.add_exception_handler(RequestValidationError, validation_error)
    for router in (*ROUTERS, links_router):
        app.include_router(router)
    app.mount("/static", StaticFiles(directory=STATIC), name="static")
    return app


def main(cfg) -> int:
    start_service("ui", cfg, uses_torch=False)
    stop = stop_event()  # uvicorn re-raises the signal that stopped it: then it only sets this event
    keys, ui = Keys(cfg.bus.prefix), cfg.ui
    settings = LiveSettings(poll_s=ui.live_poll_s, status_period_s=cfg.runtime.status_period_s,
                            stale_after_s=max(5.0, 3 * cfg.runtime.status_period_s))
    links = parse_link_controls(ui.link_controls)
    store = Store(cfg.base.data_dir)
    try:
        with open_session(cfg.zenoh) as session:
            publisher = ZenohPublisher(session, keys)
            token = session.liveliness().declare_token(keys.alive("base", "ui"))
            redelivery = Redelivery(session, keys, store, publisher, ui.redeliver)
            sync = FeedbackSync(session, keys, store, publisher, ui.feedback_resend_s, ui.redeliver)
            server = uvicorn.Server(uvicorn.Config(create_app(store, publisher, settings, links), host=ui.host,
                                                   port=ui.port, log_config=None, access_log=False,
                                                   lifespan="off", log_level=cfg.runtime.log_level.lower()))
            log.info("serving %s on http://%s:%d (API docs at /docs)", store.root, ui.host, ui.port)
            if ui.host not in ("127.0.0.1", "localhost", "::1"):
                log.warning("bound to %s: the UI is reachable from the network, without authentication", ui.host)
            try:
                if not stop.is_set():  # a stop that came while the session was opening
                    server.run()
            finally:
                sync.close()
                redelivery.close()
                token.undeclare()
    finally:
        store.close()
    log.info("stopped")
    return 0
