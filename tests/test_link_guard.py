"""The robot peers' link guard (services/link/guard.py): its states and cut rules on a given clock,
and, with real Zenoh over the relay, that a cut gives a fresh session that routes both ways."""
from __future__ import annotations

import logging
import threading
import time

import pytest

from services.link.guard import LinkGuard, Reopen, SessionGuard, State, Thresholds, _addr, shutdown_sockets
from services.link import topology

T = Thresholds(token_unseen_s=6.0, orphan_s=0.5, partial_s=3.0)
A, B = ("tcp/127.0.0.1:5001", "tcp/127.0.0.1:7448?prio=0-3"), ("tcp/127.0.0.1:5002", "tcp/127.0.0.1:7448?prio=4-7")
A2, B2 = ("tcp/127.0.0.1:5003", A[1]), ("tcp/127.0.0.1:5004", B[1])


def test_thresholds_follow_the_lease():
    assert Thresholds.from_lease(3.0) == Thresholds(token_unseen_s=6.0, orphan_s=0.5, partial_s=3.0,
                                                    check_after_s=3.0, check_period_s=15.0, check_misses=2)
    assert Thresholds.from_lease(0.2).orphan_s == 0.2


def test_the_routers_check_is_due_a_while_after_the_links_change_then_periodically():
    g = LinkGuard(T)
    g.observe(0.0, [A, B], False, True)
    assert not g.check_due(5.0)                          # unverified: token-unseen's business
    g.observe(1.0, [A, B], True, True)
    assert not g.check_due(2.9) and g.check_due(3.0)     # links came up at 0.0
    assert g.checked(3.1, seen=True) is None and g.misses == 0
    assert not g.check_due(18.0) and g.check_due(18.1)   # then every check_period_s
    g.observe(18.5, [A, B2], True, True)                 # a link replaced: check the transport again soon
    assert not g.check_due(21.4) and g.check_due(21.5)
    g.unanswered(21.6)                                   # no answer is no evidence: asked again later
    assert g.verdict is None and not g.check_due(24.5) and g.check_due(24.6)
    g.defer_check(24.6)                                  # a token just declared gets its round trips
    assert not g.check_due(27.5) and g.check_due(27.6)


def test_two_answers_in_a_row_that_declarations_were_lost_ask_for_a_reopen():
    g = LinkGuard(T)
    g.observe(0.0, [A, B], True, True)
    assert g.checked(3.0, seen=False) is None and g.misses == 1
    assert g.checked(6.0, seen=True) is None and g.misses == 0        # it had only been late
    assert g.checked(21.0, seen=True, missing=["airint/alive/base/inbox"]) is None
    g.observe(22.0, [A, B2], True, True)                              # a changed transport starts afresh
    assert g.misses == 0
    assert g.checked(25.0, seen=False) is None
    v = g.checked(28.0, seen=False, missing=["airint/alive/base/inbox"])
    assert v.reason == "declarations-lost"
    assert "lacks this service's token" in v.message and "airint/alive/base/inbox" in v.message
    g2 = LinkGuard(T)
    g2.observe(0.0, [A, B], True, True)
    g2.observe(1.0, [], False, False)                                 # the link went down meanwhile
    assert g2.checked(3.0, seen=False) is None and g2.misses == 0 and not g2.check_due(10.0)


def test_no_transport_is_down_and_never_asks():
    g = LinkGuard(T)
    for t in range(0, 100, 5):
        assert g.observe(float(t), [], token=False) is None
    assert g.state is State.DOWN and g.verdict is None


def test_links_with_the_token_are_up_and_never_asked_to_reopen():
    g = LinkGuard(T)
    assert g.observe(0.0, [A], False, True) is None and g.state is State.UNVERIFIED
    assert g.observe(0.5, [A, B], True, True) is None and g.state is State.UP
    for t in range(1, 60):
        assert g.observe(float(t), [A, B], True, True) is None
    assert g.verdict is None


def test_links_without_the_token_ask_for_a_reopen_after_token_unseen():
    g = LinkGuard(T)
    assert g.observe(0.0, [A, B], False, True) is None
    assert g.observe(5.9, [A, B], False, True) is None
    verdict = g.observe(6.0, [A, B], False, True)
    assert isinstance(verdict, Reopen) and verdict.reason == "token-unseen"


def test_a_token_that_vanishes_while_the_links_stay_is_a_reopen_too():
    g = LinkGuard(T)
    g.observe(0.0, [A, B], True, True)
    assert g.observe(10.0, [A, B], False, True) is None and g.state is State.UNVERIFIED   # its clock starts here
    assert g.observe(15.9, [A, B], False, True) is None
    assert g.observe(16.0, [A, B], False, True).reason == "token-unseen"


def test_a_band_link_lost_while_the_other_stays_is_a_reopen_after_partial_s():
    g = LinkGuard(T)
    g.observe(0.0, [A, B], True, True)
    assert g.observe(1.0, [A], True, True) is None                    # B closed, A lived on
    assert g.observe(3.9, [A], True, True) is None
    assert g.observe(4.0, [A], True, True).reason == "partial-loss"
    g2 = LinkGuard(T)
    g2.observe(0.0, [A, B], True, True)
    assert g2.observe(1.0, [A, B2], True, True) is None                # B replaced within one look ...
    assert g2.observe(4.0, [A, B2], True, True).reason == "partial-loss"   # ... into the same transport


def test_a_partial_loss_as_the_whole_link_goes_down_is_no_reopen():
    """A blackout: the band links' leases run out one after the other and zenoh closes the transport."""
    g = LinkGuard(T)
    g.observe(0.0, [A, B], True, True)
    assert g.observe(1.0, [A], True, True) is None
    assert g.observe(1.5, [], False, False) is None and g.state is State.DOWN
    assert g.observe(9.0, [A2, B2], True, True) is None
    assert g.observe(20.0, [A2, B2], True, True) is None and g.verdict is None


def test_a_whole_new_transport_is_not_a_partial_loss():
    g = LinkGuard(T)
    g.observe(0.0, [A, B], True, True)
    assert g.observe(1.0, [A2, B2], True, True) is None              # every old link gone: a fresh transport
    assert g.observe(1.1, [], False, False) is None and g.state is State.DOWN
    assert g.observe(5.0, [A, B], True, True) is None and g.verdict is None


def test_a_transport_without_links_asks_for_a_reopen_after_orphan_s():
    """Gap 3 (docs/link.md): the session keeps the base router's transport with no link in it;
    zenoh neither closes nor redials it."""
    g = LinkGuard(T)
    g.observe(0.0, [A, B], True, True)
    assert g.observe(1.0, [], True, transport=True) is None and g.state is State.ORPHANED
    assert g.observe(1.4, [], True, transport=True) is None
    verdict = g.observe(1.5, [], True, transport=True)
    assert verdict is not None and verdict.reason == "orphaned"


def test_a_transport_that_closes_or_gets_links_again_is_no_orphan():
    g = LinkGuard(T)
    g.observe(0.0, [A, B], True, True)
    assert g.observe(1.0, [], True, transport=True) is None          # the last link closing: a moment
    assert g.observe(1.1, [], False, transport=False) is None and g.state is State.DOWN
    assert g.observe(9.0, [], False, transport=False) is None        # a long outage is not an orphan
    assert g.observe(9.3, [], False, transport=True) is None         # a transport opening: a moment
    assert g.observe(9.4, [A2, B2], True, transport=True) is None and g.state is State.UP
    assert g.observe(21.0, [], True, transport=True) is None         # orphaned again: a fresh clock
    assert g.observe(21.4, [], True, transport=True) is None
    assert g.verdict is None


def test_after_a_verdict_the_guard_says_nothing_more():
    g = LinkGuard(T)
    g.observe(0.0, [A, B], True, True)
    g.observe(1.0, [A], True, True)
    assert g.observe(4.0, [A], True, True).reason == "partial-loss"
    assert g.observe(2.0, [], True, True) is None and g.observe(9.0, [], True, True) is None
    assert g.verdict.reason == "partial-loss"


class _Shown:
    """What a session's ``info`` shows: a router transport, and links in it or not."""

    class _T:
        def __init__(self, whatami):
            self.zid, self.whatami = "b0", whatami

    def __init__(self, links):
        import zenoh

        self._links = links
        self.info = self
        self.transports = lambda: [self._T(zenoh.WhatAmI.ROUTER)]

    def links(self):
        return self._links

    def liveliness(self):
        return self

    def declare_subscriber(self, *a, **k):
        return self

    def undeclare(self):
        pass


def test_the_session_guard_sets_lost_for_an_orphaned_transport():
    """The wiring from what a session shows to ``lost``, which ends the service's loop
    (:func:`services.link.topology.service_sessions`); the rules themselves are tested above."""
    guard = SessionGuard(_Shown(links=[]), "airint/alive/base/router", T, logging.getLogger("test-guard"))
    try:
        assert guard.lost.wait(3.0)
        assert guard.guard.state is State.ORPHANED and guard.guard.verdict.reason == "orphaned"
    finally:
        guard.close()


def test_service_sessions_reopen_only_when_lost(monkeypatch):
    """A lost session is closed before the next one opens; stop or a healthy end opens none."""
    events = []

    class Opened:
        def __init__(self, cfg, name, log):
            self.n = sum(1 for e in events if e[0] == "open")
            events.append(("open", self.n))
            self.lost = self.n < 2          # the first two sessions are found lost

        def close(self):
            events.append(("close", self.n))

    monkeypatch.setattr(topology, "ServiceSession", Opened)
    stop = threading.Event()
    seen = [o.n for o in topology.service_sessions(None, "filter", logging.getLogger("t"), stop)]
    assert seen == [0, 1, 2]
    assert events == [("open", 0), ("close", 0), ("open", 1), ("close", 1), ("open", 2), ("close", 2)]
    events.clear()
    stop.set()   # stopping: the lost session is closed and none opened after it
    assert [o.n for o in topology.service_sessions(None, "filter", logging.getLogger("t"), stop)] == [0]
    assert events == [("open", 0), ("close", 0)]


def test_a_reopen_that_fails_is_retried_and_a_failed_close_is_survived(monkeypatch, caplog):
    """Chaos scenario 1 [tun], clean-clone run on 98501c0: zenoh gave a lost session's close up
    ("close operation timed out") and the exception ended the filter. Now the close's error is
    logged, and a new session that cannot open yet (the old one may hold the listening port) is
    retried until it opens or the service stops."""
    opens = []

    class Session:
        def close(self):
            raise RuntimeError("close operation timed out!")

    def fake_open(conf):
        opens.append(conf)
        if len(opens) in (2, 3):
            raise RuntimeError("Address already in use")
        return Session()

    monkeypatch.setattr(topology.zenoh, "open", fake_open)
    monkeypatch.setattr(topology, "service_config", lambda cfg, name: name)
    cfg = type("Cfg", (), {"zenoh": type("Z", (), {"mode": "client"})()})()
    stop = threading.Event()
    log = logging.getLogger("t-reopen")
    gen = topology.service_sessions(cfg, "filter", log, stop)
    first = next(gen)
    first.guard = type("G", (), {"lost": threading.Event(), "close": lambda self: None})()
    first.guard.lost.set()                       # the guard asks for a new session
    monkeypatch.setattr(topology, "REOPEN_RETRY_S", 0.01)
    with caplog.at_level(logging.INFO, "t-reopen"):
        second = next(gen)                       # the close raised; two opens failed; the fourth opened
    assert len(opens) == 4 and isinstance(second.session, Session) and not second.lost
    text = caplog.text
    assert "closing the zenoh session failed" in text and "retrying every" in text and "after 2 failed tries" in text
    stop.set()
    assert list(gen) == []


def test_addresses_of_locators():
    assert _addr("tcp/127.0.0.1:7448?prio=0-3") == ("127.0.0.1", 7448)
    assert _addr("tls/[::1]:7450") == ("::1", 7450)
    assert shutdown_sockets([("tcp/127.0.0.1:1", "tcp/127.0.0.1:2"), ("garbage", "x")]) == 0


@pytest.mark.zenoh
def test_a_band_link_lost_alone_gives_a_new_session_that_routes_both_ways():
    """The mechanism, with real Zenoh over the relay: one band link's socket shut down (a band link
    dying alone, as under heavy loss) makes the guard ask for a reopen; ``service_sessions`` closes
    the session and opens a new one (a new zenoh id), which routes both ways again."""
    from shared.config import load_config
    from shared.wire.bus import open_session, qos_kwargs, wait_until
    from tests.chaos_helpers import PeerLink

    t = PeerLink()
    cfg = t.robot_cfg.override({("zenoh", "mode"): "peer"})
    base = open_session(load_config(env={}).zenoh, connect=[t.base_endpoint])
    got = {"up": [], "down": []}
    base_sub = base.declare_subscriber("p/up", lambda s: got["up"].append(time.time()))
    stop, zids, t_cut = threading.Event(), [], [0.0]

    def base_pings():
        while not stop.is_set():
            try:
                base.put("p/down", b"1", **qos_kwargs("control"))
            except Exception:   # closed at the end
                return
            time.sleep(0.05)

    threading.Thread(target=base_pings, daemon=True).start()
    try:
        for opened in topology.service_sessions(cfg, "filter", logging.getLogger("test-guard"), stop):
            robot = opened.session
            zids.append(str(robot.info.zid()))
            robot.declare_subscriber("p/down", lambda s: got["down"].append(time.time()))
            guard = opened.guard
            assert wait_until(lambda: guard.guard.state is State.UP and len(guard.router_links()) == 2, 10), guard.guard.state
            if len(zids) == 1:
                links = sorted(guard.router_links())
                assert shutdown_sockets(links[:1]) == 1
                t_cut[0] = time.time()
                assert opened.guard.lost.wait(5 + T.partial_s), guard.guard.state
                assert guard.guard.verdict.reason == "partial-loss"
                continue
            while not stop.is_set():   # the second session: puts must cross both ways again
                robot.put("p/up", b"1", **qos_kwargs("control"))
                if all(any(x > t_cut[0] for x in g) for g in got.values()):
                    stop.set()
                time.sleep(0.05)
                assert time.time() - t_cut[0] < 10, got
        assert len(zids) == 2 and zids[0] != zids[1]
        assert all(any(x > t_cut[0] for x in g) for g in got.values())
    finally:
        stop.set()
        base_sub.undeclare()
        base.close()
        t.close()


class _Reply:
    def __init__(self, payload):
        self.ok = None if payload is None else type("S", (), {"payload": type("P", (), {"to_bytes": lambda _s: payload})()})()


class _Answering(_Shown):
    """A session with links and the router's token whose check replies are given."""

    def __init__(self, answers):
        super().__init__(links=[type("Link", (), {"src": A[0], "dst": A[1], "zid": "b0"})()])
        self.answers, self.asked = list(answers), []

    def declare_subscriber(self, key, cb, **k):
        import zenoh

        cb(type("Tok", (), {"kind": zenoh.SampleKind.PUT, "key_expr": "airint/alive/base/router"})())
        return self

    def get(self, key, cb, timeout):
        self.asked.append(key)
        if self.answers:
            cb(_Reply(self.answers.pop(0)))


def test_unusable_check_answers_are_no_evidence_and_logged_once(caplog):
    """A truncated, version-99 or garbage answer (a router of another version, a bad peer) never
    asks for a reopen; the guard logs it once and asks again later. An error reply (zenoh sends one
    when a query times out on a lossy link) is no answer, not logged."""
    from shared.wire.protocol import LinkSeen

    good = LinkSeen(robot="r1", service="filter", seen=1).encode()
    v99 = good.replace(b"\xa1v\x01", b"\xa1v\x63")
    assert v99 != good
    answers = [good[:-3], v99, None, b"\xc1garbage", good]
    fast = Thresholds(token_unseen_s=6.0, orphan_s=0.5, partial_s=3.0, check_after_s=0.2, check_period_s=0.2)
    session = _Answering(answers)
    with caplog.at_level(logging.INFO, "test-checks"):
        guard = SessionGuard(session, "airint/alive/base/router", fast, logging.getLogger("test-checks"),
                             check_key="airint/link/seen/r1/filter")
        try:
            guard.start_checks()
            assert wait_for(lambda: guard.checks["answered"] >= 1, 10), guard.checks
            assert guard.checks["bad"] == 3 and guard.checks["unanswered"] == 1
            assert not guard.lost.is_set() and guard.guard.misses == 0
        finally:
            guard.close()
    assert caplog.text.count("check answer is unusable") == 1
    assert set(session.asked) == {"airint/link/seen/r1/filter"}


def wait_for(pred, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.05)
    return pred()


@pytest.mark.zenoh
def test_the_base_router_answers_the_check_and_a_lost_declaration_asks_for_a_reopen():
    """With real Zenoh over the relay: the base router (``LinkChecks``, as services/link/router.py
    runs it) tells a peer whether it holds its token and which base tokens it has. A service whose
    token it holds stays up; one whose token the router lacks (as when the router rebuilt its
    transport while the peer kept its own, clean-clone chaos run 2026-12-20) and one that lacks a
    base token the router holds are both asked to reopen after two checks; bad check keys get an
    error reply, logged once, and the router goes on answering."""
    from shared.wire.bus import open_session
    from shared.config import load_config
    from shared.wire.protocol import Keys, LinkSeen, decode
    from tests.chaos_helpers import PeerLink

    t = PeerLink()
    keys = Keys(t.robot_cfg.bus.prefix)
    robot = t.robot_cfg.bus.robot_id
    cfg = t.robot_cfg.override({("zenoh", "mode"): "peer"})
    fast = Thresholds(token_unseen_s=6.0, orphan_s=0.5, partial_s=3.0, check_after_s=0.3, check_period_s=0.3)
    log = logging.getLogger("test-checks")
    guards, client = [], None
    try:
        opened = topology.ServiceSession(cfg, "filter", log)
        guards.append(opened)
        opened.guard.close()                          # the same wiring, with thresholds a test can wait for
        opened.guard = SessionGuard(opened.session, keys.alive("base", "router"), fast, log,
                                    base_tokens=keys.alive("base", "*"), check_key=keys.link_seen(robot, "filter"))
        token = opened.declare_token()                # kept: zenoh undeclares a token object dropped
        assert wait_for(lambda: opened.guard.checks["answered"] >= 3, 15), (opened.guard.checks, sorted(t.checks._alive))
        assert not opened.lost and opened.guard.guard.misses == 0

        ghost = t.robot_peer("detector")              # its check asks for a token nobody declared
        g = SessionGuard(ghost, keys.alive("base", "router"), fast, log, base_tokens=keys.alive("base", "*"),
                         check_key=keys.link_seen(robot, "ghost"))
        guards.append(g)
        g.start_checks()
        assert g.lost.wait(15), (g.guard.state, g.checks)
        assert g.guard.verdict.reason == "declarations-lost" and "lacks this service's token" in g.guard.verdict.message

        inbox = t.base.liveliness().declare_token(keys.alive("base", "inbox"))   # a base token ...
        blind = t.robot_peer("camera")
        b = SessionGuard(blind, keys.alive("base", "router"), fast, log,   # ... this guard cannot see
                         check_key=keys.link_seen(robot, "camera"))
        guards.append(b)
        blind_token = blind.liveliness().declare_token(keys.alive(robot, "camera"))
        b.start_checks()
        assert b.lost.wait(15), (b.guard.state, b.checks)
        assert "airint/alive/base/inbox" in b.guard.verdict.message.replace(keys.prefix, "airint")
        assert not opened.lost                        # the healthy one saw the inbox's token arrive

        client = open_session(load_config(env={}).zenoh, connect=[t.base_endpoint])
        for key in (f"{keys.prefix}/link/seen/{robot}", keys.link_seen("base", "filter")):   # short; a reserved id
            replies = list(client.get(key, timeout=3.0))
            assert replies and all(r.ok is None for r in replies), key
        assert t.checks.counters["bad_keys"] == 2
        ok = [decode(LinkSeen, r.ok.payload.to_bytes()) for r in client.get(keys.link_seen(robot, "filter"), timeout=3.0)]
        assert [(m.seen, keys.alive("base", "inbox") in m.tokens) for m in ok] == [(1, True)]
        for tok in (inbox, blind_token, token):
            tok.undeclare()
    finally:
        for x in guards:
            x.close()
        if client is not None:
            client.close()
        t.close()
