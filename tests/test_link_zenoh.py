"""The link topology over the relay, with real Zenoh: robot peers and the base router, priority links,
outage detection and recovery, reset, TLS. Everything on loopback, in this process (sessions), but
the base router process test at the end."""
from __future__ import annotations

import shutil
import subprocess
import threading
import time

import pytest

from shared.wire.bus import open_session, qos_kwargs, wait_until
from shared.config import load_config
from services.link.emulator import LinkSettings
from services.link.topology import base_router_config, check_bands, link_endpoints, robot_peer_config, robot_peers
from tests.chaos_helpers import PeerLink, control_latency, link_cfg, write_link_report

pytestmark = [pytest.mark.zenoh, pytest.mark.slow]

BANDS = '["tcp/127.0.0.1:7448?prio=0-3","tcp/127.0.0.1:7448?prio=4-7"]'


def test_endpoints_and_session_configs():
    assert link_endpoints("127.0.0.1:7448", ["0-3", "4-7"]) == ["tcp/127.0.0.1:7448?prio=0-3",
                                                                "tcp/127.0.0.1:7448?prio=4-7"]
    assert link_endpoints("tcp/10.0.0.2:7450", [], tls=True) == ["tls/10.0.0.2:7450"]
    with pytest.raises(ValueError, match="cover"):
        check_bands(["0-3", "5-7"])
    with pytest.raises(ValueError, match="0-7"):
        check_bands(["0-9"])
    cfg = link_cfg()
    assert [n for n, _ in robot_peers(cfg)] == ["camera", "filter", "detector"]
    # each robot service: a peer listening at its own endpoint, linked to those before it and the link
    camera, filt, det = (robot_peer_config(cfg, n) for n in ("camera", "filter", "detector"))
    assert camera.get_json("mode") == '"peer"'
    assert camera.get_json("listen/endpoints") == '["tcp/127.0.0.1:7451"]'
    assert camera.get_json("connect/endpoints") == BANDS
    assert filt.get_json("connect/endpoints") == '["tcp/127.0.0.1:7451",' + BANDS[1:]
    assert det.get_json("listen/endpoints") == '["tcp/127.0.0.1:7453"]'
    assert det.get_json("connect/endpoints") == '["tcp/127.0.0.1:7451","tcp/127.0.0.1:7452",' + BANDS[1:]
    probe = robot_peer_config(cfg, "probe", through_link=False)        # not a listed service: links to all
    assert probe.get_json("listen/endpoints") == "[]"
    assert probe.get_json("connect/endpoints") == '["tcp/127.0.0.1:7451","tcp/127.0.0.1:7452","tcp/127.0.0.1:7453"]'
    assert filt.get_json("scouting/gossip/enabled") == "false"      # no dialling what another robot's peers are
    assert filt.get_json("transport/link/tx/lease") == "3000"
    assert filt.get_json("transport/unicast/max_links") == "3"
    base = base_router_config(cfg)
    assert base.get_json("mode") == '"router"'
    assert base.get_json("listen/endpoints") == '["tcp/127.0.0.1:7449","tcp/127.0.0.1:7450"]'
    assert base.get_json("routing/router/peers_failover_brokering") == "false"
    with pytest.raises(ValueError, match="tls_ca"):
        robot_peer_config(link_cfg(tls=True), "camera")
    for bad in (["camera"], ["=tcp/127.0.0.1:1"], ["camera=127.0.0.1:1"], ["a=tcp/h:1", "a=tcp/h:2"]):
        with pytest.raises(ValueError, match="robot_peers"):
            robot_peers(link_cfg(robot_peers=bad))


class Counter:
    """A counter each way every 50 ms (control QoS), with arrival times: ``up`` from a robot peer
    (``filter``) to a client of the base router, ``down`` back."""

    def __init__(self, t: PeerLink):
        self.t = t
        self.robot = t.robot_peer("filter")
        self.base = open_session(load_config(env={}).zenoh, connect=[t.base_endpoint])
        self.got: dict[str, list[float]] = {"up": [], "down": []}
        self.subs = [self.base.declare_subscriber("probe/up", lambda s: self.got["up"].append(time.time())),
                     self.robot.declare_subscriber("probe/down", lambda s: self.got["down"].append(time.time()))]
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        i = 0
        while not self.stop.is_set():
            try:
                self.robot.put("probe/up", str(i).encode(), **qos_kwargs("control"))
                self.base.put("probe/down", str(i).encode(), **qos_kwargs("control"))
            except Exception:  # closing
                return
            i += 1
            time.sleep(0.05)

    def wait_flowing(self, timeout: float = 6.0) -> None:
        """Messages cross both ways before the test starts. (Two fresh zenoh 1.10.2 *routers*
        sometimes linked without routing, which a restart repaired; a peer of the base router needs
        nothing of the kind, and this guards that.)"""
        assert wait_until(lambda: min(map(len, self.got.values())) > 5, timeout), (
            f"a fresh robot peer linked to the base router but did not route both ways in {timeout:.0f} s: "
            f"{ {d: len(g) for d, g in self.got.items()} }")

    def first_since(self, t: float) -> dict[str, float | None]:
        """Per direction, seconds from ``t`` to the first message after it (None: none yet)."""
        return {d: next((round(x - t, 2) for x in g if x > t), None) for d, g in self.got.items()}

    def flowing_since(self, t: float) -> bool:
        return None not in self.first_since(t).values()

    def close(self):
        self.stop.set()
        self.thread.join(2)
        for sub in self.subs:
            sub.undeclare()
        self.base.close()


@pytest.fixture
def link():
    t = PeerLink()
    yield t
    t.close()


def test_blackhole_is_noticed_within_the_lease_and_recovered_within_a_second_or_two(link):
    c = Counter(link)
    try:
        assert wait_until(link.linked, 10)
        c.wait_flowing()
        link.relay.control.set({"up": False})
        t_down = time.time()
        assert wait_until(lambda: not link.linked(), 8)              # lease 3 s (+ polling)
        noticed = time.time() - t_down
        time.sleep(max(0.0, 6.0 - noticed))
        link.relay.control.set({"up": True})
        t_up = time.time()
        assert wait_until(lambda: c.flowing_since(t_up), 10), f"not both ways within 10 s: {c.first_since(t_up)}"
        again = c.first_since(t_up)
        write_link_report("relay_blackhole_6s", {"noticed_after_s": round(noticed, 2), "messages_again_after_s": again})
        assert 2.0 <= noticed <= 5.0, noticed
        assert max(again.values()) <= 2.0, again                     # connect retry 0.5 s
    finally:
        c.close()


@pytest.mark.parametrize("warmup_s", [0.0, 3.0], ids=["right-after-first-routing", "after-3s"])
def test_reset_cuts_and_the_link_comes_straight_back(link, warmup_s):
    """Every TCP connection cut. Right after the first message crossed is the case that left two
    bare routers stuck for good in 12-20 of 20 runs (the upstream reproduction below); the peers
    recovered in 20 of 20 (docs/link.md), and must here."""
    c = Counter(link)
    try:
        assert wait_until(link.linked, 10)
        c.wait_flowing()
        time.sleep(warmup_s)
        before = link.relay.control.status()["accepted"]
        link.relay.control.reset()
        t = time.time()
        assert wait_until(lambda: link.relay.control.status()["accepted"] >= before + 2, 5)
        assert wait_until(lambda: c.flowing_since(t + 0.2), 10), f"not both ways within 10 s: {c.first_since(t + 0.2)}"
        again = c.first_since(t + 0.2)
        write_link_report(f"relay_reset_warmup_{warmup_s:g}s", {"messages_again_after_s": again})
        assert max(again.values()) <= 2.0, again                     # reconnect retry 0.5 s (measured: 0.2 s)
    finally:
        c.close()


@pytest.mark.xfail(reason="zenoh 1.10.2 upstream: two routers reset within their first second of routing "
                          "no longer route towards the one that dialled, or not at all (stuck in 12-20 of 20 runs; "
                          "bench/link_recovery). The product has no router⇄router session any more: its robot "
                          "services are peers of the base router", strict=False)
def test_upstream_reproduction_reset_right_after_first_routing():
    """Reproduction of the stuck state that made the product drop its robot router: the two router
    configs it ran, every connection reset as soon as one message crossed each way."""
    from research.link_recovery import one_run

    run = one_run("bands", "reset", give_up_s=10.0, warmup_s=0.0)
    write_link_report("upstream_reset_after_first_routing", run)
    assert run["result"] == "recovered", run


def test_priority_links_keep_control_messages_ahead_of_scenes():
    """Saturated 1 Mbit relay: small INTERACTIVE messages vs ~30 kB scenes, one TCP link vs one per band."""
    figures = {}
    for name, bands in (("one_link", ()), ("link_per_priority_band", ("0-3", "4-7"))):
        t = PeerLink(LinkSettings(rate_kbit=1000), bands=bands)
        try:
            robot = t.robot_peer("filter")
            assert wait_until(t.linked, 10)
            time.sleep(0.5)                                           # every band's link
            conns = len(t.relay.control.status()["connections"])
            figures[name] = {**control_latency("", t.base_endpoint, seconds=10.0, open_robot=lambda: robot),
                             "tcp_connections": conns}
        finally:
            t.close()
    write_link_report("priority_links_1mbit_saturated", figures)
    one, split = figures["one_link"], figures["link_per_priority_band"]
    assert one["up"]["n"] and split["up"]["n"], figures              # fresh peers route at once
    assert one["tcp_connections"] == 1 and split["tcp_connections"] == 2, figures
    assert split["up"]["lost"] == 0 and split["up"]["p99"] <= 0.5, figures      # behind bulk, same direction
    assert one["up"]["p50"] >= 4 * max(split["up"]["p50"], 0.05), figures        # one link: queued behind scenes


def openssl(*args: str) -> None:
    subprocess.run(["openssl", *args], check=True, capture_output=True, timeout=60)


def make_ca(d, name: str) -> dict:
    """A CA and one certificate for 127.0.0.1/localhost signed by it (openssl CLI)."""
    d.mkdir(parents=True, exist_ok=True)
    ca_key, ca, key, csr, cert = (d / f"{name}-{x}" for x in ("ca.key", "ca.pem", "key.pem", "csr.pem", "cert.pem"))
    ext = d / f"{name}-ext.cnf"
    ext.write_text("subjectAltName=IP:127.0.0.1,DNS:localhost\nbasicConstraints=CA:FALSE\n"
                   "keyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth,clientAuth\n")
    openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(ca_key), "-out", str(ca), "-days", "2",
            "-subj", f"/CN={name} test CA", "-addext", "basicConstraints=critical,CA:TRUE",
            "-addext", "keyUsage=critical,keyCertSign,cRLSign")
    openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", str(key), "-out", str(csr), "-subj", f"/CN={name} router")
    openssl("x509", "-req", "-in", str(csr), "-CA", str(ca), "-CAkey", str(ca_key), "-CAcreateserial", "-out", str(cert),
            "-days", "2", "-extfile", str(ext))
    assert "BEGIN PRIVATE KEY" in key.read_text()                     # PKCS#8, what rustls reads
    return {"tls": True, "tls_ca": str(ca), "tls_cert": str(cert), "tls_key": str(key)}


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command to make test certificates")
def test_tls_link_and_a_robot_without_the_right_certificate_cannot_join(tmp_path):
    good = make_ca(tmp_path / "good", "good")
    t = PeerLink(tls_files=good)
    try:
        c = Counter(t)
        try:
            assert wait_until(t.linked, 15), "TLS link with the right certificates did not come up"
            c.wait_flowing(10)
        finally:
            c.close()
    finally:
        t.close()
    rogue = make_ca(tmp_path / "rogue", "rogue")                      # a certificate our CA never signed
    intruder = {**good, "tls_cert": rogue["tls_cert"], "tls_key": rogue["tls_key"]}
    t = PeerLink(tls_files=good, robot_tls_files=intruder)
    try:
        t.robot_peer("filter")
        assert not wait_until(t.linked, 6), "a robot peer with a foreign certificate joined"
        assert len(list(t.base.info.peers_zid())) == 0
    finally:
        t.close()
    plain = PeerLink(tls_files=good, robot_tls_files={"tls": False})  # and one without TLS at all
    try:
        plain.robot_peer("filter")
        assert not wait_until(plain.linked, 4)
    finally:
        plain.close()


def test_the_base_router_process_logs_robot_peers_coming_and_going_and_stops_cleanly():
    """``airint link router``: a robot peer arriving on the link endpoint and leaving is logged (the
    evidence the chaos tests and an operator read); SIGINT ends it with code 0."""
    from tests.procs import Service, free_port

    listen, link_port = f"tcp/127.0.0.1:{free_port()}", free_port()
    router = Service("base-router", ["link", "router", "--listen", listen, "--link", f"127.0.0.1:{link_port}"])
    peer = None
    try:
        assert router.wait_for_output("base router", 30), router.output
        cfg = link_cfg(relay_listen=f"127.0.0.1:{link_port}", robot_peers=[f"filter=tcp/127.0.0.1:{free_port()}"])
        import zenoh
        peer = zenoh.open(robot_peer_config(cfg, "filter"))
        assert router.wait_for_output("link up: peer", 15), router.output
        assert wait_until(lambda: router.output.count("link band") >= 2, 10), router.output   # one per band
        peer.close()
        peer = None
        assert router.wait_for_output("link lost: peer", 15), router.output
        assert router.alive()
    finally:
        if peer is not None:
            peer.close()
        router.stop()
    assert router.proc.returncode == 0, router.output
