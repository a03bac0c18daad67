"""The TUN forwarder between two fresh network namespaces: real TCP through real packet loss (root)."""
from __future__ import annotations

import os
import queue
import shutil
import subprocess
import sys
import threading
import time

import pytest

from services.link.control import LinkControl, call, serve_control
from services.link.tun import BASE_IP, ROBOT_IP, NetnsPair, TunForwarder, run_ip
from tests.chaos_helpers import write_link_report
from tests.procs import free_port

pytestmark = [
    pytest.mark.chaos,
    pytest.mark.skipif(os.geteuid() != 0, reason="needs root: network namespaces and TUN devices"),
    pytest.mark.skipif(not os.path.exists("/dev/net/tun") or shutil.which("ip") is None,
                       reason="needs /dev/net/tun and iproute2"),
]

SERVER = ("import socket\ns=socket.socket();s.setsockopt(socket.SOL_SOCKET,socket.SO_REUSEADDR,1)\n"
          f"s.bind(('{BASE_IP}',9000));s.listen()\n"
          "while True:\n c,_=s.accept();n=0\n while (d:=c.recv(65536)): n+=len(d)\n c.sendall(str(n).encode());c.close()\n")
CLIENT = ("import socket,sys,time\nt=time.time();s=socket.create_connection(('" + BASE_IP + "',9000),timeout=20)\n"
          "s.sendall(bytes(int(sys.argv[1])));s.shutdown(1);print(s.recv(100).decode(),round(time.time()-t,3))\n")


@pytest.fixture
def tun():
    pair = NetnsPair()
    control = LinkControl(seed=1)
    fwd = server = None
    try:
        fwd = TunForwarder(control, pair.robot, pair.base)
        sink = subprocess.Popen(pair.exec_prefix("base") + [sys.executable, "-c", SERVER])
        time.sleep(0.5)
        yield pair, control
    finally:
        if fwd is not None:
            sink.kill()
            sink.wait(5)
            fwd.close()
        pair.close()
    assert pair.robot not in run_ip("netns", "list").stdout           # cleaned up


def send(pair, nbytes: int, timeout: float = 30) -> tuple[int, float]:
    r = subprocess.run(pair.exec_prefix("robot") + [sys.executable, "-c", CLIENT, str(nbytes)], capture_output=True,
                       text=True, timeout=timeout)
    assert r.returncode == 0, r.stderr
    got, took = r.stdout.split()
    return int(got), float(took)


def test_namespaces_are_joined_only_through_the_forwarder(tun):
    pair, control = tun
    assert send(pair, 200_000)[0] == 200_000
    control.set({"up": False})
    r = subprocess.run(pair.exec_prefix("robot") + [sys.executable, "-c", CLIENT.replace("timeout=20", "timeout=2"),
                                                    "10"], capture_output=True, text=True, timeout=30)
    assert r.returncode != 0                                           # blackhole: the SYN vanishes
    assert control.status()["counters"]["dropped_down"] > 0
    control.set({"up": True})
    assert send(pair, 1000)[0] == 1000


def test_real_packet_loss_delay_and_rate(tun):
    pair, control = tun
    control.set({"loss_pct": 30, "delay_ms": 50})
    got, lossy = send(pair, 100_000, 60)
    dropped = control.status()["counters"]["dropped_loss"]
    control.set({"loss_pct": 0, "delay_ms": 0, "rate_kbit": 1000})
    got2, rated = send(pair, 250_000, 60)
    write_link_report("tun_tcp_transfers", {"100kB_loss30_delay50_s": lossy, "packets_dropped": dropped,
                                            "250kB_at_1000kbit_s": rated})
    assert got == 100_000 and dropped > 10                             # TCP retransmitted through real loss
    assert got2 == 250_000 and 1.6 <= rated <= 4.0, rated              # 2 Mbit at 1 Mbit/s


def test_control_api_drives_the_forwarder(tun):
    pair, control = tun
    port = free_port()
    server = serve_control(control, "127.0.0.1", port)
    try:
        st = call(f"127.0.0.1:{port}", "POST", "/set", {"delay_ms": 100})
        assert st["kind"] == "tun" and st["settings"]["delay_ms"] == 100
        _, took = send(pair, 1000)
        assert took >= 0.3                                             # SYN, data, FIN each cross 2 x 100 ms
    finally:
        server.shutdown()


# --- reset: `ss -K` of the link's TCP sockets in both namespaces -----------------------------------

# Echo server in the base namespace: one IPv4 listener on BASE_IP:9001 and one dual-stack listener on
# [::]:9002 (its accepted sockets are AF_INET6 with a v4-mapped peer, ::ffff:10.77.0.1). Each connection
# echoes until it ends and then prints how it ended.
ECHO_SERVER = """
import socket, sys, threading
lock = threading.Lock()
def say(line):                     # one whole line at a time (print from two threads can interleave)
    with lock:
        sys.stdout.write(line + "\\n"); sys.stdout.flush()
def outcome(c):
    try:
        while (d := c.recv(65536)):
            c.sendall(d)
        return "eof"
    except ConnectionResetError: return "reset"
    except ConnectionAbortedError: return "aborted"
    except socket.timeout: return "timeout"
    except OSError as e: return "error:%s" % e.errno
def serve(s, port):
    while True:
        c, peer = s.accept()
        c.settimeout(20)
        threading.Thread(target=lambda c=c: say("end %d %s" % (port, outcome(c))), daemon=True).start()
s4 = socket.socket(); s4.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
s4.bind((sys.argv[1], 9001)); s4.listen()
s6 = socket.socket(socket.AF_INET6); s6.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
s6.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_V6ONLY, 0); s6.bind(("::", 9002)); s6.listen()
threading.Thread(target=serve, args=(s6, 9002), daemon=True).start()
print("listening", flush=True)
serve(s4, 9001)
"""
# Client in the robot namespace: one connection to each given port, an echo on each ("ready"), then
# either "ok" and exit (once) or block in recv on every socket and print how each ended (hold).
ECHO_CLIENT = """
import socket, sys, threading
lock = threading.Lock()
def say(line):                     # one whole line at a time (print from two threads can interleave)
    with lock:
        sys.stdout.write(line + "\\n"); sys.stdout.flush()
host, mode, ports = sys.argv[1], sys.argv[2], [int(p) for p in sys.argv[3:]]
socks = [socket.create_connection((host, p), timeout=5) for p in ports]
for s in socks:
    s.sendall(b"ping")
    assert s.recv(4) == b"ping"
print("ready", flush=True)
if mode == "once":
    print("ok", flush=True); sys.exit(0)
def outcome(s):
    s.settimeout(15)
    try:
        return "eof" if not s.recv(10) else "data"
    except ConnectionResetError: return "reset"
    except ConnectionAbortedError: return "aborted"
    except socket.timeout: return "timeout"
    except OSError as e: return "error:%s" % e.errno
ts = [threading.Thread(target=lambda s=s, p=p: say("end %d %s" % (p, outcome(s)))) for s, p in zip(socks, ports)]
for t in ts: t.start()
for t in ts: t.join()
"""
CUT = {"reset", "aborted", "eof"}          # what a cut socket sees; never "timeout" or "data"


class Lines:
    """A process whose stdout lines are read in a thread, so every wait for one is bounded."""

    def __init__(self, cmd: list[str]):
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.queue: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.queue.put(line.strip())

    def next(self, timeout: float) -> str:
        try:
            return self.queue.get(timeout=timeout)
        except queue.Empty:
            self.stop()
            raise AssertionError(f"no line within {timeout} s; stderr: {self.proc.stderr.read()[-2000:]}") from None

    def ends(self, n: int, timeout: float) -> dict[int, str]:
        """The next n "end PORT OUTCOME" lines, all within ``timeout`` seconds from now."""
        deadline, out = time.monotonic() + timeout, {}
        while len(out) < n:
            _, port, what = self.next(max(0.01, deadline - time.monotonic())).split()
            out[int(port)] = what
        return out

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(5)


@pytest.fixture
def echo(tun):
    pair, control = tun
    procs: list[Lines] = []

    def client(mode: str = "hold", ports=(9001, 9002)) -> Lines:
        c = Lines(pair.exec_prefix("robot") + [sys.executable, "-c", ECHO_CLIENT, BASE_IP, mode, *map(str, ports)])
        procs.append(c)
        assert c.next(10) == "ready"
        return c

    server = Lines(pair.exec_prefix("base") + [sys.executable, "-c", ECHO_SERVER, BASE_IP])
    procs.append(server)
    try:
        assert server.next(10) == "listening"
        yield pair, control, server, client
    finally:
        for p in procs:
            p.stop()


def link_sockets(pair) -> str:
    """The TCP sockets still connected across the link, in both namespaces (``ss`` output lines)."""
    out = []
    for side, peer in (("robot", BASE_IP), ("base", ROBOT_IP)):
        r = subprocess.run(pair.exec_prefix(side) + ["ss", "-H", "-t", "-n", "dst", peer], capture_output=True,
                           text=True, timeout=10)
        out += [f"{side}: {line}" for line in r.stdout.splitlines() if line.strip()]
    return "\n".join(out)


def assert_new_connection_works(client) -> None:
    c = client("once")
    assert c.next(10) == "ok"


def test_reset_cuts_the_links_tcp_connections_in_both_namespaces(echo):
    pair, control, server, client = echo
    held = client()
    assert link_sockets(pair).count("ESTAB") == 4                      # 2 client sockets + 2 accepted ones
    t = time.monotonic()
    control.reset()
    assert set(held.ends(2, 5).values()) <= CUT                        # the robot's sockets are cut ...
    assert set(server.ends(2, 5).values()) <= CUT                      # ... and the base's
    assert time.monotonic() - t < 5
    st = control.status()
    assert st["resets"] == 1
    assert st["last_reset"]["killed"]["robot"] == 2 and st["last_reset"]["left"] == {"robot": 0, "base": 0}
    assert "ESTAB" not in link_sockets(pair)
    assert_new_connection_works(client)                                # the link stays up
    assert set(server.ends(2, 5).values()) == {"eof"}                  # (that client closed cleanly)

    port = free_port()                                                 # the same through the control API
    api = serve_control(control, "127.0.0.1", port)
    try:
        held = client()
        st = call(f"127.0.0.1:{port}", "POST", "/reset")
        assert st["resets"] == 2 and st["kind"] == "tun"
        assert set(held.ends(2, 5).values()) <= CUT
        assert set(server.ends(2, 5).values()) <= CUT
    finally:
        api.shutdown()
    assert_new_connection_works(client)


def test_reset_while_the_link_is_down_cuts_both_ends_locally(echo):
    pair, control, server, client = echo
    held = client()
    control.set({"up": False})                                         # blackhole: no RST can cross now
    control.reset()
    # each namespace's sockets are killed where they are: ECONNABORTED, not a RST from the other side
    assert held.ends(2, 5) == {9001: "aborted", 9002: "aborted"}
    assert server.ends(2, 5) == {9001: "aborted", 9002: "aborted"}
    assert "ESTAB" not in link_sockets(pair)
    st = control.status()
    assert st["resets"] == 1 and st["last_reset"] == {"killed": {"robot": 2, "base": 2}, "left": {"robot": 0, "base": 0}}
    control.set({"up": True})
    assert_new_connection_works(client)
