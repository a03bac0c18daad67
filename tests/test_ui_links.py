"""The UI's link panel API (/api/links) against a real link control server (services/link/control.py).

What the operator's buttons do (up/down, loss, delay), how bad input is refused (422, the link
unchanged), and that an unreachable or misbehaving control API is a 503/502, never a crash.
"""
from __future__ import annotations

import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest
from fastapi.testclient import TestClient

from shared.config import load_config
from services.annotator_ui.app import create_app
from services.annotator_ui.links import LinkTarget, parse_link_controls
from services.base.store import Store
from services.link.control import LinkControl, serve_control
from tests.basestation import RecordingPublisher
from tests.procs import free_port


@pytest.fixture
def link():
    control = LinkControl(seed=1)
    port = free_port()
    server = serve_control(control, "127.0.0.1", port)
    yield control, f"127.0.0.1:{port}"
    server.shutdown()
    server.server_close()


@pytest.fixture
def garbage_control():
    """A 'control API' that answers GET with non-JSON and POST with a 500."""
    class Handler(BaseHTTPRequestHandler):
        def log_message(self, *args):
            pass

        def _send(self, code, body: bytes):
            self.send_response(code)
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def do_GET(self):
            self._send(200, b"hello, not json")

        def do_POST(self):
            self.rfile.read(int(self.headers.get("Content-Length") or 0))
            self._send(500, json.dumps({"error": "emulator exploded"}).encode())

    server = ThreadingHTTPServer(("127.0.0.1", free_port()), Handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    yield f"127.0.0.1:{server.server_address[1]}"
    server.shutdown()
    server.server_close()


@pytest.fixture
def make_client(tmp_path):
    stores, clients = [], []

    def make(links):
        store = Store(tmp_path / f"base{len(stores)}")
        stores.append(store)
        c = TestClient(create_app(store, RecordingPublisher(), links=links))
        clients.append(c.__enter__())
        return clients[-1]

    yield make
    for c in clients:
        c.__exit__(None, None, None)
    for s in stores:
        s.close()


def test_status_and_the_operators_buttons_change_the_real_link(link, make_client):
    control, address = link
    client = make_client(parse_link_controls([address]))
    links = client.get("/api/links").json()
    assert [(l["id"], l["robot"], l["reachable"], l["state"]) for l in links] == [("link", None, True, "up")]
    assert links[0]["address"] == address and links[0]["settings"]["loss_pct"] == 0.0

    r = client.post("/api/links/link", json={"up": False})
    assert r.status_code == 200, r.text
    assert r.json()["state"] == "down" and control.settings.up is False
    assert client.get("/api/links/link").json()["state"] == "down"

    r = client.post("/api/links/link", json={"up": True, "loss_pct": 30, "delay_ms": 100, "jitter_ms": 20,
                                             "rate_kbit": 1000})
    assert r.status_code == 200, r.text
    s = control.settings
    assert (s.up, s.loss_pct, s.delay_ms, s.jitter_ms, s.rate_kbit) == (True, 30.0, 100.0, 20.0, 1000.0)
    assert r.json()["state"] == "impaired" and r.json()["settings"]["delay_ms"] == 100.0

    r = client.post("/api/links/link", json={"loss_pct": 0, "delay_ms": 0, "jitter_ms": 0, "rate_kbit": 0})
    assert r.json()["state"] == "up"


@pytest.mark.parametrize("body, field", [({}, None), ({"loss_pct": 101}, "loss_pct"), ({"delay_ms": -1}, "delay_ms"),
                                         ({"jitter_ms": "a lot"}, "jitter_ms"), ({"up": "maybe"}, "up"),
                                         ({"rate_kbit": -5}, "rate_kbit"), ({"reset": True}, "reset"),
                                         ({"loss_pct": None, "up": None}, None)])
def test_bad_settings_are_refused_and_change_nothing(link, make_client, body, field):
    control, address = link
    client = make_client(parse_link_controls([address]))
    r = client.post("/api/links/link", json=body)
    assert r.status_code == 422, r.text
    if field is not None:
        assert any(field in d["loc"] for d in r.json()["detail"]), r.json()
    assert control.changes == 0 and control.settings.up


def test_unknown_link_is_404_and_no_links_configured_is_an_empty_list(link, make_client):
    _, address = link
    client = make_client(parse_link_controls([f"robot2={address}"]))
    assert client.get("/api/links").json()[0]["id"] == "robot2"
    r = client.post("/api/links/link", json={"up": False})
    assert r.status_code == 404 and "robot2" in r.json()["detail"]
    assert client.get("/api/links/bad%20id").status_code == 422
    empty = make_client([])
    assert empty.get("/api/links").json() == []
    r = empty.get("/api/links/link")
    assert r.status_code == 404 and "ui.link_controls" in r.json()["detail"]


def test_unreachable_control_is_503_and_listed_as_unreachable(make_client):
    address = f"127.0.0.1:{free_port()}"  # nothing listens there
    client = make_client(parse_link_controls([address]))
    listed = client.get("/api/links")
    assert listed.status_code == 200
    assert listed.json()[0]["state"] == "unreachable" and not listed.json()[0]["reachable"]
    assert "not reachable" in listed.json()[0]["error"]
    r = client.get("/api/links/link")
    assert r.status_code == 503 and address in r.json()["detail"]
    r = client.post("/api/links/link", json={"up": False})
    assert r.status_code == 503 and "not reachable" in r.json()["detail"]


def test_a_misbehaving_control_is_502(garbage_control, make_client):
    client = make_client(parse_link_controls([garbage_control]))
    r = client.get("/api/links/link")
    assert r.status_code == 502 and "not JSON" in r.json()["detail"]
    r = client.post("/api/links/link", json={"up": False})
    assert r.status_code == 502 and "emulator exploded" in r.json()["detail"]
    assert client.get("/api/links").json()[0]["state"] == "unreachable"


def test_link_controls_setting():
    targets = parse_link_controls(["127.0.0.1:7480", "ugv2=10.0.0.5:7481", "tcp/127.0.0.1:7482"])
    assert targets == [LinkTarget("link", "127.0.0.1:7480", None), LinkTarget("ugv2", "10.0.0.5:7481", "ugv2"),
                       LinkTarget("link2", "tcp/127.0.0.1:7482", None)]
    for bad in (["no port"], ["a b=127.0.0.1:1"], ["x=1.2.3.4:5", "x=1.2.3.4:6"]):
        with pytest.raises(ValueError, match="ui.link_controls"):
            parse_link_controls(bad)
    assert load_config(env={}).ui.link_controls == []
    cfg = load_config(env={"AIRINT__UI__LINK_CONTROLS": '["ugv1=127.0.0.1:7480"]'})
    assert parse_link_controls(cfg.ui.link_controls)[0].robot == "ugv1"


def test_cli_flag_and_launcher_pass_the_relays_control_to_the_ui():
    from cli.main import build_parser, overrides
    from services.launcher import service_commands

    args = build_parser().parse_args(["ui", "--link-control", "127.0.0.1:1", "--link-control", "ugv2=127.0.0.1:2"])
    assert overrides(args)[("ui", "link_controls")] == ["127.0.0.1:1", "ugv2=127.0.0.1:2"]
    cfg = load_config(env={})
    ui = dict(service_commands(None, cfg))["ui"]
    assert ui[ui.index("--link-control") + 1] == cfg.link.control
    cfg = load_config(env={"AIRINT__UI__LINK_CONTROLS": '["ugv9=127.0.0.1:9"]'})
    assert "--link-control" not in dict(service_commands(None, cfg))["ui"]   # the config's own list wins


# -- the link control API itself, spoken to byte by byte (bad requests a client library would not send)
def _raw(addr: str, request: bytes, timeout: float = 5.0) -> tuple[int, dict]:
    """Send ``request`` as is; (status, JSON body) of the reply. Bounded in time: never hangs."""
    import socket

    host, port = addr.split(":")
    with socket.create_connection((host, int(port)), timeout=timeout) as s:
        s.sendall(request)
        s.shutdown(socket.SHUT_WR)
        data = b""
        while chunk := s.recv(65536):
            data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    return int(head.split()[1]), json.loads(body)


@pytest.mark.parametrize("request_bytes, status, message", [
    (b"POST /set HTTP/1.1\r\nHost: x\r\nContent-Length: ten\r\n\r\n{}", 400, "Content-Length: not a whole number"),
    (b"POST /set HTTP/1.1\r\nHost: x\r\nContent-Length: -1\r\n\r\n{}", 400, "Content-Length: not a whole number"),
    (b"POST /set HTTP/1.1\r\nHost: x\r\nContent-Length: 2000000\r\n\r\n{}", 400, "larger than 1000000"),
    (b"POST /set HTTP/1.1\r\nHost: x\r\nContent-Length: 9\r\n\r\nnot json!", 400, "not JSON"),
    (b"POST /set HTTP/1.1\r\nHost: x\r\nContent-Length: 4\r\n\r\n\"\xff\xfe\"", 400, "not JSON"),
    (b"POST /set HTTP/1.1\r\nHost: x\r\nContent-Length: 2\r\n\r\n[]", 400, "expected a JSON object"),
    (b"POST /nowhere HTTP/1.1\r\nHost: x\r\nContent-Length: 2\r\n\r\n{}", 404, "no such resource"),
    (b"GET /nowhere HTTP/1.1\r\nHost: x\r\n\r\n", 404, "no such resource"),
    (b"PUT /set HTTP/1.1\r\nHost: x\r\nContent-Length: 2\r\n\r\n{}", 405, "not allowed"),
])
def test_the_link_control_api_refuses_bad_requests_and_keeps_serving(link, request_bytes, status, message):
    control, addr = link
    before = control.settings
    code, body = _raw(addr, request_bytes)
    assert code == status and message in body["error"]
    assert control.settings == before  # nothing changed
    code, body = _raw(addr, b"GET /status HTTP/1.1\r\nHost: x\r\n\r\n")  # and it still answers
    assert code == 200 and body["settings"] == before.to_dict() and body["changes"] == control.changes == 0
