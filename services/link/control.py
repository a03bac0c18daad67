"""The link emulators' one control interface: a small HTTP JSON API on 127.0.0.1.

``GET /status`` → settings, counters, connections, schedule. ``POST /set`` with
``{"up": false}`` / ``{"loss_pct": 30, "delay_ms": 100, "rate_kbit": 1000}`` changes settings
(only the names given). ``POST /reset`` cuts every connection. ``POST /schedule`` with a schedule
(``services.link.emulator.parse_schedule``) starts it, replacing a running one; ``DELETE /schedule`` stops it.
A bad body is answered 400 with a message naming the field.

:class:`LinkControl` holds the state both emulators read; the emulator registers ``on_change``
and ``on_reset`` hooks (the relay hops to its event loop from there).
"""
from __future__ import annotations

import json
import logging
import threading
import time
import urllib.error
import urllib.request
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any, Callable

from services.link.emulator import Impairment, LinkError, LinkSettings, Step, parse_schedule

log = logging.getLogger("link")


class LinkControl:
    """Current settings + impairment decisions + the running schedule. Thread-safe."""

    def __init__(self, settings: LinkSettings | None = None, seed: int = 0):
        self.impairment = Impairment(settings, seed)
        self.lock = threading.RLock()
        self.on_change: list[Callable[[LinkSettings, LinkSettings], None]] = []
        self.on_reset: list[Callable[[], None]] = []
        self.status_extra: Callable[[], dict] = dict
        self.resets = 0
        self.changes = 0
        self._schedule: tuple[threading.Thread, threading.Event, list[Step], float] | None = None

    @property
    def settings(self) -> LinkSettings:
        return self.impairment.settings

    def set(self, changes: dict[str, Any]) -> LinkSettings:
        with self.lock:
            old = self.impairment.settings
            new = old.updated(changes)
            self.impairment.set(new)
            self.changes += 1
        if new != old:
            log.info("link %s", describe(new))
        for hook in self.on_change:
            hook(old, new)
        return new

    def reset(self) -> None:
        with self.lock:
            self.resets += 1
        log.info("link reset: every connection cut")
        for hook in self.on_reset:
            hook()

    def start_schedule(self, steps: list[Step]) -> None:
        self.stop_schedule()
        stop = threading.Event()
        started = time.monotonic()
        thread = threading.Thread(target=self._run_schedule, args=(steps, stop, started), daemon=True,
                                  name="link-schedule")
        self._schedule = (thread, stop, steps, started)
        log.info("schedule of %d steps over %.1f s started", len(steps), steps[-1].at_s if steps else 0.0)
        thread.start()

    def stop_schedule(self) -> None:
        if self._schedule is not None:
            self._schedule[1].set()
            self._schedule[0].join(2)
            self._schedule = None

    def _run_schedule(self, steps: list[Step], stop: threading.Event, started: float) -> None:
        for step in steps:
            if stop.wait(max(0.0, started + step.at_s - time.monotonic())):
                return
            if step.changes:
                self.set(step.changes)
            if step.reset:
                self.reset()
        log.info("schedule done")

    def status(self) -> dict:
        with self.lock:
            out = {"settings": self.settings.to_dict(), "counters": dict(self.impairment.counters),
                   "resets": self.resets, "changes": self.changes, "schedule": None}
        if self._schedule is not None:
            thread, _, steps, started = self._schedule
            out["schedule"] = {"steps": len(steps), "elapsed_s": round(time.monotonic() - started, 3),
                               "running": thread.is_alive()}
        out.update(self.status_extra())
        return out


def describe(s: LinkSettings) -> str:
    if not s.up:
        return "DOWN (blackhole)"
    parts = [f"loss {s.loss_pct:g}%" if s.loss_pct else "", f"delay {s.delay_ms:g}±{s.jitter_ms:g} ms" if s.delay_ms or s.jitter_ms else "",
             f"rate {s.rate_kbit:g} kbit/s" if s.rate_kbit else ""]
    return "up" + "".join(f", {p}" for p in parts if p)


#: Largest request body the control API reads (a schedule of thousands of steps is far below it).
MAX_BODY = 1_000_000


class _Handler(BaseHTTPRequestHandler):
    control: LinkControl  # set on the subclass made by serve_control

    def log_message(self, fmt, *args):  # quiet: the link logs its own changes
        log.debug("control %s", fmt % args)

    def _reply(self, code: int, body: Any) -> None:
        data = json.dumps(body).encode()
        self.send_response(code)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        self.wfile.write(data)

    def _body(self) -> Any:
        text = (self.headers.get("Content-Length") or "0").strip()
        if not text.isdigit():  # int() would raise, and a negative length would read until the peer closes
            self.close_connection = True  # the body's end is unknown: no more requests on this connection
            raise LinkError(f"Content-Length: not a whole number of bytes ({text[:40]!r})")
        n = int(text)
        if n > MAX_BODY:
            self.close_connection = True  # not read: the rest of the connection is that body
            raise LinkError(f"body: {n} bytes, larger than {MAX_BODY} (1 MB)")
        raw = self.rfile.read(n) if n else b"{}"
        try:
            return json.loads(raw)
        except ValueError as e:  # not JSON, or not UTF-8 (UnicodeDecodeError)
            raise LinkError(f"body: not JSON ({type(e).__name__}: {str(e)[:80]})") from None

    def do_GET(self):
        if self.path.rstrip("/") in ("", "/status"):
            return self._reply(200, self.control.status())
        self._reply(404, {"error": f"no such resource {self.path}"})

    def do_POST(self):
        try:
            path = self.path.rstrip("/")
            body = self._body()
            if path == "/set":
                if not isinstance(body, dict):
                    raise LinkError("body: expected a JSON object of settings")
                self.control.set(body)
            elif path == "/reset":
                self.control.reset()
            elif path == "/schedule":
                self.control.start_schedule(parse_schedule(body))
            else:
                return self._reply(404, {"error": f"no such resource {self.path}"})
        except (LinkError, TypeError) as e:
            log.warning("link control: %s %s refused: %s", self.command, self.path[:80], e)
            return self._reply(400, {"error": str(e)})
        self._reply(200, self.control.status())

    def _not_allowed(self):
        self._reply(405, {"error": f"method {self.command} not allowed: GET /status, POST /set|/reset|/schedule, "
                                   f"DELETE /schedule"})

    do_PUT = do_PATCH = _not_allowed

    def do_DELETE(self):
        if self.path.rstrip("/") == "/schedule":
            self.control.stop_schedule()
            return self._reply(200, self.control.status())
        self._reply(404, {"error": f"no such resource {self.path}"})


def serve_control(control: LinkControl, host: str, port: int) -> ThreadingHTTPServer:
    """Serve the API in a daemon thread; ``.shutdown()`` stops it. Binds only what it is told."""
    handler = type("LinkControlHandler", (_Handler,), {"control": control})
    server = ThreadingHTTPServer((host, port), handler)
    server.daemon_threads = True
    threading.Thread(target=server.serve_forever, daemon=True, name="link-control").start()
    return server


def split_hostport(text: str, default_host: str = "127.0.0.1") -> tuple[str, int]:
    """``"127.0.0.1:7480"``, ``":7480"`` or ``"7480"`` → (host, port)."""
    text = text.removeprefix("tcp/")
    host, _, port = text.rpartition(":")
    try:
        return host or default_host, int(port)
    except ValueError:
        raise LinkError(f"{text!r}: expected host:port") from None


def call(control: str, method: str, path: str, body: Any | None = None, timeout: float = 5.0) -> dict:
    """One request to a control API at ``host:port`` (the CLI and the tests use this)."""
    host, port = split_hostport(control)
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(f"http://{host}:{port}{path}", data=data, method=method,
                                 headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=timeout) as resp:
            return json.loads(resp.read())
    except urllib.error.HTTPError as e:
        try:
            message = json.loads(e.read()).get("error", str(e))
        except (json.JSONDecodeError, AttributeError):
            message = str(e)
        raise LinkError(message) from None


def set_changes(args) -> dict:
    """The ``POST /set`` body that ``airint link set`` flags ask for."""
    changes: dict = LinkSettings().to_dict() if args.clear else {}
    if args.down:
        changes["up"] = False
    if args.up:
        changes["up"] = True
    for name in ("loss_pct", "delay_ms", "jitter_ms", "rate_kbit", "rto_ms"):
        if getattr(args, name) is not None:
            changes[name] = getattr(args, name)
    return changes


def run_command(cmd: str, args, cfg) -> int:
    """``airint link set|status|schedule``: ask the running emulator's control API; exit code."""
    import sys

    from services.link.emulator import load_schedule, schedule_to_wire

    control = cfg.link.control
    try:
        if cmd == "set":
            changes = set_changes(args)
            if not changes and not args.reset:
                print("airint link set: nothing to change (see --help)", file=sys.stderr)
                return 2
            out = call(control, "POST", "/set", changes) if changes else None
            if args.reset:
                out = call(control, "POST", "/reset", {})
            print(json.dumps(out["settings"]))
            return 0
        if cmd == "status":
            print(json.dumps(call(control, "GET", "/status"), indent=2))
            return 0
        if args.stop:
            call(control, "DELETE", "/schedule")
            return 0
        if not args.file:
            print("airint link schedule: give a FILE or --stop", file=sys.stderr)
            return 2
        out = call(control, "POST", "/schedule", schedule_to_wire(load_schedule(args.file)))
        print(json.dumps(out["schedule"]))
        return 0
    except LinkError as e:
        print(f"airint link {cmd}: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"airint link {cmd}: control API at {control} not reachable ({e}); is the emulator running?",
              file=sys.stderr)
        return 1
