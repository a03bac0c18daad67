"""The TCP relay on loopback: blackhole, reset, delay, rate, the control API and `airint link`."""
from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading
import time

import pytest

from shared.wire.bus import wait_until
from services.link.emulator import LinkSettings
from services.link.control import call
from tests.chaos_helpers import RelayThread
from tests.procs import REPO


class EchoServer:
    """A TCP echo server on loopback (the relay's upstream)."""

    def __init__(self):
        self.sock = socket.socket()
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen()
        self.addr = self.sock.getsockname()
        self.accepted = 0
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self):
        while True:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return
            self.accepted += 1
            threading.Thread(target=self._echo, args=(conn,), daemon=True).start()

    @staticmethod
    def _echo(conn):
        with conn:
            try:
                while data := conn.recv(65536):
                    conn.sendall(data)
            except OSError:
                pass

    def close(self):
        self.sock.close()


@pytest.fixture
def echo():
    server = EchoServer()
    yield server
    server.close()


@pytest.fixture
def relay(echo):
    r = RelayThread(echo.addr)
    yield r
    r.close()


def connect(relay) -> socket.socket:
    s = socket.create_connection(relay.listen, timeout=5)
    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return s


def recv_exactly(s: socket.socket, n: int, timeout: float = 10.0) -> bytes:
    s.settimeout(timeout)
    out = b""
    while len(out) < n:
        data = s.recv(n - len(out))
        if not data:
            raise ConnectionError("closed")
        out += data
    return out


def rtt(s: socket.socket) -> float:
    t = time.monotonic()
    s.sendall(b"ping")
    assert recv_exactly(s, 4) == b"ping"
    return time.monotonic() - t


def test_pass_through_and_delay(relay):
    with connect(relay) as s:
        assert rtt(s) < 0.2
        relay.control.set({"delay_ms": 100})
        times = [rtt(s) for _ in range(5)]
        assert all(0.19 <= t < 0.6 for t in times), times        # 100 ms each way
        relay.control.set({"delay_ms": 0, "jitter_ms": 0})
        assert rtt(s) < 0.2


def test_rate_limit(relay):
    relay.control.set({"rate_kbit": 800})                           # 100 kB/s each way
    data = bytes(100_000)
    with connect(relay) as s:
        t = time.monotonic()
        threading.Thread(target=s.sendall, args=(data,), daemon=True).start()
        assert recv_exactly(s, len(data), 20) == data
        took = time.monotonic() - t
    assert 0.8 <= took <= 3.0, took                                  # ~1 s (a loaded machine: slower)


def test_blackhole_holds_connections_silently_then_cuts_the_holed_ones(relay, echo):
    with connect(relay) as s:
        assert rtt(s) < 0.5
        relay.control.set({"up": False})
        s.sendall(b"lost")
        s.settimeout(1.0)
        with pytest.raises(socket.timeout):                         # nothing comes back, nothing is closed
            s.recv(10)
        with connect(relay) as late:                                 # a new connection is accepted and held
            late.sendall(b"hello?")
            late.settimeout(0.5)
            with pytest.raises(socket.timeout):
                late.recv(10)
            accepted = echo.accepted
            assert accepted == 1                                     # ... and never reached the base
            status = relay.control.status()
            assert len(status["connections"]) == 2 and status["counters"]["dropped_down"] >= 2
            relay.control.set({"up": True})
            # both lost bytes: their streams have holes, so they are cut once the link is back
            s.settimeout(5.0)
            late.settimeout(5.0)
            for sock in (s, late):
                with pytest.raises((ConnectionError, OSError)):
                    if not sock.recv(10):
                        raise ConnectionError("closed")
    with connect(relay) as fresh:                                    # a new connection works at once
        assert rtt(fresh) < 0.5


def test_reset_cuts_every_connection(relay):
    socks = [connect(relay) for _ in range(3)]
    try:
        for s in socks:
            assert rtt(s) < 0.5
        relay.control.reset()
        for s in socks:
            s.settimeout(5)
            with pytest.raises((ConnectionError, OSError)):
                if not s.recv(10):
                    raise ConnectionError("closed")
        assert relay.control.status()["resets"] == 1
        with connect(relay) as s:
            assert rtt(s) < 0.5
    finally:
        for s in socks:
            s.close()


def test_loss_stalls_but_never_corrupts(relay):
    relay.control.set({"loss_pct": 30, "rto_ms": 50})
    with connect(relay) as s:
        payload = bytes(range(256)) * 64
        for _ in range(5):
            s.sendall(payload)
            assert recv_exactly(s, len(payload), 20) == payload
    assert relay.control.status()["counters"]["stalled_loss"] > 0


def test_control_api_http(relay):
    st = call(relay.control_addr, "GET", "/status")
    assert st["settings"]["up"] and st["kind"] == "relay"
    st = call(relay.control_addr, "POST", "/set", {"loss_pct": 30, "delay_ms": 100, "rate_kbit": 1000})
    assert st["settings"] == {**LinkSettings().to_dict(), "loss_pct": 30.0, "delay_ms": 100.0, "rate_kbit": 1000.0}
    from services.link.emulator import LinkError
    with pytest.raises(LinkError, match="loss_pct"):
        call(relay.control_addr, "POST", "/set", {"loss_pct": "lots"})
    with pytest.raises(LinkError, match="unknown link setting"):
        call(relay.control_addr, "POST", "/set", {"speed": 1})
    st = call(relay.control_addr, "POST", "/schedule", {"flap": {"down_s": 0.3, "up_s": 0.3, "count": 2}})
    assert st["schedule"]["steps"] == 4
    time.sleep(0.15)                                                # a flap starts with its outage
    assert call(relay.control_addr, "GET", "/status")["settings"]["up"] is False
    time.sleep(0.3)
    assert call(relay.control_addr, "GET", "/status")["settings"]["up"] is True
    time.sleep(0.9)
    st = call(relay.control_addr, "GET", "/status")
    assert st["settings"]["up"] is True and st["schedule"]["running"] is False


def airint(*args, timeout=30) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cli", *args], cwd=REPO, capture_output=True,
                          text=True, timeout=timeout)


def test_cli_set_status_schedule(relay, tmp_path):
    ctl = ["--control", relay.control_addr]
    r = airint("link", "set", "--loss", "30", "--delay-ms", "100", "--rate-kbit", "1000", *ctl)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["loss_pct"] == 30.0 and relay.control.settings.rate_kbit == 1000.0
    r = airint("link", "set", "--down", *ctl)
    assert r.returncode == 0 and relay.control.settings.up is False and relay.control.settings.delay_ms == 100
    r = airint("link", "set", "--up", "--clear", "--reset", *ctl)
    assert r.returncode == 0 and relay.control.settings == LinkSettings() and relay.control.resets == 1
    r = airint("link", "status", *ctl)
    assert r.returncode == 0 and json.loads(r.stdout)["kind"] == "relay"
    sched = tmp_path / "outage.toml"
    sched.write_text("[[steps]]\nat = 0.5\nup = false\n\n[[steps]]\nat = 2.5\nup = true\n")
    r = airint("link", "schedule", str(sched), *ctl)
    assert r.returncode == 0, r.stderr
    assert wait_until(lambda: relay.control.settings.up is False, 5)
    assert wait_until(lambda: relay.control.settings.up is True, 5)
    bad = tmp_path / "bad.json"
    bad.write_text('{"steps": [{"at": 1, "loss_pct": 300}]}')
    r = airint("link", "schedule", str(bad), *ctl)
    assert r.returncode == 2 and "loss_pct" in r.stderr
    r = airint("link", "status", "--control", "127.0.0.1:1")
    assert r.returncode == 1 and "not reachable" in r.stderr
