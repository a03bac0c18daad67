"""The UI's link panel: ``/api/links`` proxies the link emulators' control APIs (docs/link.md).

``ui.link_controls`` lists them, each ``host:port`` (a link every robot uses) or
``NAME=host:port`` (the link of robot NAME). ``GET /api/links`` shows every link's state,
``GET``/``POST /api/links/{id}`` one link's status or new settings. The emulator's API is
plain HTTP on 127.0.0.1, so the browser never talks to it directly: it goes through here, where
the body is validated first (422 names the field). A control API that does not answer is 503,
one that answers with an error or garbage 502; the UI itself keeps running.
"""
from __future__ import annotations

import json
import logging
import re
from dataclasses import dataclass
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, HTTPException, Path
from pydantic import BaseModel, ConfigDict, Field, model_validator
from starlette.requests import HTTPConnection

from shared.config import ConfigError
from services.link.emulator import LinkError
from services.link.control import call, split_hostport

log = logging.getLogger("ui")
LINK_ID = r"^[A-Za-z0-9_-]{1,64}$"
TIMEOUT_S = 2.0  # a blackholed control address must not hold a request (or the page's poll) long


@dataclass(frozen=True)
class LinkTarget:
    id: str
    address: str            # host:port of its control API
    robot: str | None       # the robot it carries; None = every robot


def parse_link_controls(entries: list[str]) -> list[LinkTarget]:
    """``["127.0.0.1:7480", "ugv2=10.0.0.5:7480"]`` → targets ``link`` (every robot) and ``ugv2``."""
    targets: list[LinkTarget] = []
    unnamed = 0
    for entry in entries:
        name, sep, address = str(entry).strip().rpartition("=")
        if sep and not re.match(LINK_ID, name):
            raise ConfigError(f"ui.link_controls: {entry!r}: the name before '=' must match {LINK_ID}")
        try:
            split_hostport(address)
        except LinkError as e:
            raise ConfigError(f"ui.link_controls: {entry!r}: {e}") from None
        if not sep:
            unnamed += 1
            name = "link" if unnamed == 1 else f"link{unnamed}"
        if any(t.id == name for t in targets):
            raise ConfigError(f"ui.link_controls: link {name!r} is listed twice")
        targets.append(LinkTarget(name, address, name if sep else None))
    return targets


class LinkSettingsOut(BaseModel):
    up: bool
    loss_pct: float
    delay_ms: float
    jitter_ms: float
    rate_kbit: float
    rto_ms: float = 0.0


class LinkOut(BaseModel):
    id: str
    address: str = Field(description="host:port of the emulator's control API")
    robot: str | None = Field(description="the robot this link carries; null = every robot")
    reachable: bool = Field(description="its control API answered")
    state: Literal["up", "impaired", "down", "unreachable"] = Field(
        description="up = a perfect link, impaired = loss/delay/jitter/rate set, down = blackhole")
    settings: LinkSettingsOut | None = None
    counters: dict[str, Any] = Field(default_factory=dict, description="the emulator's counters")
    kind: str | None = Field(None, description="relay or tun")
    connections: int | None = Field(None, description="TCP connections through the relay")
    schedule: dict[str, Any] | None = Field(None, description="the running schedule, if any")
    error: str | None = Field(None, description="why it is unreachable")


class LinkSettingsIn(BaseModel):
    """Only the settings given change; the rest stay as they are."""

    model_config = ConfigDict(extra="forbid")
    up: bool | None = Field(None, description="false: blackhole (packets vanish, no clean close)")
    loss_pct: float | None = Field(None, ge=0, le=100, allow_inf_nan=False)
    delay_ms: float | None = Field(None, ge=0, le=60_000, allow_inf_nan=False, description="one-way delay")
    jitter_ms: float | None = Field(None, ge=0, le=60_000, allow_inf_nan=False, description="± uniform, one way")
    rate_kbit: float | None = Field(None, ge=0, allow_inf_nan=False, description="per direction; 0 = unlimited")

    @model_validator(mode="after")
    def _something(self):
        if not self.model_dump(exclude_none=True):
            raise ValueError("give at least one of up, loss_pct, delay_ms, jitter_ms, rate_kbit")
        return self


class LinkUnreachable(Exception):
    """The control API did not answer (503)."""


class LinkBadAnswer(Exception):
    """The control API answered with an error or something that is not its status (502)."""


def _request(target: LinkTarget, method: str, path: str, body: dict | None = None) -> dict:
    try:
        out = call(target.address, method, path, body, timeout=TIMEOUT_S)
    except LinkError as e:  # it answered, with an error status
        raise LinkBadAnswer(f"link control {target.id} at {target.address} refused: {e}") from None
    except OSError as e:    # refused, unreachable, timed out
        raise LinkUnreachable(f"link control {target.id} at {target.address} not reachable: {e}") from None
    except ValueError as e:
        raise LinkBadAnswer(f"link control {target.id} at {target.address}: not JSON ({e})") from None
    if not isinstance(out, dict) or not isinstance(out.get("settings"), dict):
        raise LinkBadAnswer(f"link control {target.id} at {target.address}: no settings in its answer")
    return out


def link_out(target: LinkTarget, status: dict) -> LinkOut:
    try:
        settings = LinkSettingsOut(**{k: v for k, v in status["settings"].items() if k in LinkSettingsOut.model_fields})
    except ValueError as e:
        raise LinkBadAnswer(f"link control {target.id} at {target.address}: bad settings ({e})") from None
    impaired = settings.loss_pct or settings.delay_ms or settings.jitter_ms or settings.rate_kbit
    conns = status.get("connections")
    counters = status.get("counters")
    schedule = status.get("schedule")
    return LinkOut(id=target.id, address=target.address, robot=target.robot, reachable=True,
                   state="down" if not settings.up else "impaired" if impaired else "up", settings=settings,
                   counters=counters if isinstance(counters, dict) else {},
                   kind=status.get("kind") if isinstance(status.get("kind"), str) else None,
                   connections=len(conns) if isinstance(conns, list) else None,
                   schedule=schedule if isinstance(schedule, dict) else None)


def fetch(target: LinkTarget) -> LinkOut:
    """The link's state; raises :class:`LinkUnreachable` / :class:`LinkBadAnswer`."""
    return link_out(target, _request(target, "GET", "/status"))


def get_links(conn: HTTPConnection) -> list[LinkTarget]:
    return getattr(conn.app.state, "links", [])


LinksDep = Annotated[list[LinkTarget], Depends(get_links)]
LinkIdPath = Annotated[str, Path(pattern=LINK_ID)]
ERRORS = {404: {"description": "no link of that id is configured (ui.link_controls)"},
          502: {"description": "the link's control API answered with an error or garbage"},
          503: {"description": "the link's control API is not reachable"}}

router = APIRouter(prefix="/api/links", tags=["link"])


def _target(links: list[LinkTarget], link_id: str) -> LinkTarget:
    for t in links:
        if t.id == link_id:
            return t
    known = ", ".join(t.id for t in links) or "none (set ui.link_controls)"
    raise HTTPException(404, f"no link {link_id!r} (configured: {known})")


def _proxy(fn, *args) -> LinkOut:
    try:
        return fn(*args)
    except LinkUnreachable as e:
        raise HTTPException(503, str(e)) from None
    except LinkBadAnswer as e:
        raise HTTPException(502, str(e)) from None


@router.get("", response_model=list[LinkOut], summary="Every configured link and its state")
def list_links(links: LinksDep) -> list[LinkOut]:
    """One entry per ``ui.link_controls`` entry; a link whose control API does not answer is
    listed with ``reachable: false``, ``state: unreachable`` and the ``error``."""
    out = []
    for t in links:
        try:
            out.append(fetch(t))
        except (LinkUnreachable, LinkBadAnswer) as e:
            out.append(LinkOut(id=t.id, address=t.address, robot=t.robot, reachable=False, state="unreachable",
                               error=str(e)))
    return out


@router.get("/{link_id}", response_model=LinkOut, summary="One link's state", responses=ERRORS)
def get_link(link_id: LinkIdPath, links: LinksDep) -> LinkOut:
    return _proxy(fetch, _target(links, link_id))


@router.post("/{link_id}", response_model=LinkOut, summary="Change a link now (up/down, loss, delay, jitter, rate)",
             responses={**ERRORS, 422: {"description": "a setting is wrong; `detail[].loc` names it"}})
def set_link(link_id: LinkIdPath, body: LinkSettingsIn, links: LinksDep) -> LinkOut:
    """What `airint link set` does: ``{"up": false}`` is a blackhole, ``{"up": true}`` ends it,
    ``{"loss_pct": 30, "delay_ms": 100}`` impairs. Returns the link's state afterwards."""
    target = _target(links, link_id)
    changes = body.model_dump(exclude_none=True)

    def post() -> LinkOut:
        out = link_out(target, _request(target, "POST", "/set", changes))
        log.info("link %s set %s by the operator", target.id, json.dumps(changes))
        return out

    return _proxy(post)
