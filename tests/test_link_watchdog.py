"""The robot router's link watchdog (services/link/watchdog.py): its states and when it restarts.

Pure, clock passed in: each test feeds what the router would see every 0.25 s and checks the state
and the restart decision at the thresholds' edges.
"""
from __future__ import annotations

import pytest

from services.link.watchdog import LinkWatchdog, State, Thresholds

BANDS = {"0-3", "4-7"}
T = Thresholds(band_missing_s=3.0, fresh_answer_s=1.5, silent_s=12.0, token_unseen_s=6.0)
NEVER = float("-inf")


def run(dog, start, end, **seen):
    """Observe every 0.25 s over [start, end); the first restart and when, or (None, end)."""
    t = start
    while t < end:
        r = dog.observe(t, **seen)
        if r is not None:
            return r, t
        t += 0.25
    return None, end


def test_a_link_that_answers_is_up_and_never_restarted():
    dog = LinkWatchdog(BANDS, T)
    assert dog.state is State.DOWN
    assert dog.observe(0.0, True, BANDS, last_answer=NEVER, peer_visible=True) is None
    assert dog.state is State.UNVERIFIED
    t = 0.25
    while t < 120:
        assert dog.observe(t, True, BANDS, last_answer=t - 0.3, peer_visible=True) is None, t
        t += 0.25
    assert dog.state is State.UP


def test_a_link_down_for_minutes_is_not_restarted():
    dog = LinkWatchdog(BANDS, T)
    r, _ = run(dog, 0.0, 300.0, base_reachable=False, bands_up=set(), last_answer=NEVER, peer_visible=False)
    assert r is None and dog.state is State.DOWN


def test_links_back_without_an_answer_restart_after_the_fresh_answer_wait():
    dog = LinkWatchdog(BANDS, T)
    run(dog, 0.0, 10.0, base_reachable=False, bands_up=set(), last_answer=5.0)
    r, at = run(dog, 10.0, 20.0, base_reachable=True, bands_up=BANDS, last_answer=5.0)   # the answer was before
    assert r.reason == "never-answered" and not r.wait_reachable and at == pytest.approx(10.0 + 1.75)
    # an answer within the wait: up, no restart
    dog = LinkWatchdog(BANDS, T)
    assert dog.observe(10.0, True, BANDS, last_answer=5.0) is None and dog.state is State.UNVERIFIED
    assert dog.observe(10.5, True, BANDS, last_answer=10.4) is None and dog.state is State.UP
    r, _ = run(dog, 10.75, 20.0, base_reachable=True, bands_up=BANDS, last_answer=10.4)
    assert r is None or r.reason == "silent"   # only the silence rule remains (12 s after 10.4)


def test_answers_that_stop_while_the_links_stay_up_restart_after_the_silence():
    dog = LinkWatchdog(BANDS, T)
    assert dog.observe(0.0, True, BANDS, last_answer=0.0) is None
    r, at = run(dog, 0.25, 60.0, base_reachable=True, bands_up=BANDS, last_answer=0.0)
    assert r.reason == "silent" and at == pytest.approx(12.25)


def test_the_silence_counts_from_the_link_s_return_not_from_before_the_outage():
    dog = LinkWatchdog(BANDS, T)
    assert dog.observe(0.0, True, BANDS, last_answer=0.0) is None
    run(dog, 0.25, 30.0, base_reachable=False, bands_up=set(), last_answer=0.0)  # 30 s outage: no answers
    # back, and answering at once: no restart although the last answer is 30 s old at the return
    assert dog.observe(30.0, True, BANDS, last_answer=0.0) is None
    assert dog.observe(30.25, True, BANDS, last_answer=30.1) is None and dog.state is State.UP


def test_a_band_missing_while_the_base_is_reachable_restarts_once_the_link_carries():
    dog = LinkWatchdog(BANDS, T)
    r, at = run(dog, 0.0, 20.0, base_reachable=True, bands_up={"0-3"}, last_answer=NEVER)
    assert r.reason == "never-answered" and at == pytest.approx(1.75)   # without answers that rule is sooner
    dog = LinkWatchdog(BANDS, T)                                         # with answers: the band rule, 3 s
    t, r = 0.0, None
    while r is None and t < 20:
        r = dog.observe(t, True, {"0-3"}, last_answer=t)
        assert r is not None or dog.state is State.BANDS_MISSING
        t += 0.25
    assert r.reason == "band-missing" and r.wait_reachable and "4-7" in r.message and t - 0.25 == pytest.approx(3.25)
    # the missing band coming back within the threshold resets it
    dog = LinkWatchdog(BANDS, T)
    run(dog, 0.0, 2.5, base_reachable=True, bands_up={"0-3"}, last_answer=0.0)
    assert dog.observe(2.5, True, BANDS, last_answer=2.4) is None
    r, _ = run(dog, 2.75, 5.5, base_reachable=True, bands_up={"0-3"}, last_answer=5.0)
    assert r is None


def test_links_up_without_the_base_router_s_token_restart():
    dog = LinkWatchdog(BANDS, T)
    t, r = 0.0, None
    while r is None and t < 20:
        r = dog.observe(t, True, BANDS, last_answer=t, peer_visible=False)
        t += 0.25
    assert r.reason == "token-unseen" and t - 0.25 == pytest.approx(6.25)
    # the token seen once resets the wait
    dog = LinkWatchdog(BANDS, T)
    for i in range(40):
        t = i * 0.25
        assert dog.observe(t, True, BANDS, last_answer=t, peer_visible=(i % 20 == 19)) is None


def test_the_base_side_watches_nothing_and_never_restarts():
    dog = LinkWatchdog(set(), Thresholds.from_lease(3.0, 1.5))
    assert Thresholds.from_lease(3.0, 1.5) == Thresholds(3.0, 1.5, 12.0, 6.0)
    r, _ = run(dog, 0.0, 100.0, base_reachable=True, bands_up={"all"})
    assert r is None and dog.state is State.UP


def test_pings_answered_but_no_beat_restart_the_router():
    """The state a link reset left under zenoh 1.10.2 (chaos scenario 6): the ping's replies come
    back along the query's path, but no put base -> robot is routed any more."""
    dog = LinkWatchdog(BANDS, T)
    t, r = 0.0, None
    while r is None and t < 20:
        r = dog.observe(t, True, BANDS, last_answer=t, peer_visible=True, last_heard=NEVER)
        assert r is not None or dog.state is State.UNVERIFIED
        t += 0.25
    assert r.reason == "never-heard" and t - 0.25 == pytest.approx(1.75)
    # beats that stop while the links stay up: after the silence
    dog = LinkWatchdog(BANDS, T)
    t, r = 0.0, None
    while r is None and t < 30:
        r = dog.observe(t, True, BANDS, last_answer=t, peer_visible=True, last_heard=min(t, 2.0))
        t += 0.25
    assert r.reason == "unheard" and t - 0.25 == pytest.approx(14.25)


def test_a_reconnection_is_a_fresh_start_even_if_the_new_links_came_before_the_old_went():
    old, new = frozenset({("z", "0-3", "a"), ("z", "4-7", "b")}), frozenset({("z", "0-3", "c"), ("z", "4-7", "d")})
    dog = LinkWatchdog(BANDS, T)
    for i in range(20):                                              # up and verified with the old links
        t = i * 0.25
        assert dog.observe(t, True, BANDS, last_answer=t, last_heard=t, links=old) is None
    assert dog.state is State.UP
    # a reset: new links appear while the old are still listed; pings answered, beats gone
    assert dog.observe(5.0, True, BANDS, last_answer=5.0, last_heard=4.75, links=old | new) is None
    assert dog.state is State.UNVERIFIED
    t, r = 5.25, None
    while r is None and t < 20:
        r = dog.observe(t, True, BANDS, last_answer=t, last_heard=4.75, links=new)
        t += 0.25
    assert r.reason == "never-heard" and t - 0.25 == pytest.approx(6.75)    # 1.5 s after the new links, not 12 s
    # the same reconnection with beats: up again, no restart
    dog = LinkWatchdog(BANDS, T)
    dog.observe(0.0, True, BANDS, last_answer=0.0, last_heard=0.0, links=old)
    assert dog.observe(5.0, True, BANDS, last_answer=5.0, last_heard=5.0, links=new) is None
    assert dog.observe(5.5, True, BANDS, last_answer=5.4, last_heard=5.4, links=new) is None and dog.state is State.UP
