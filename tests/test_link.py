"""The link emulator's pure logic: settings, token bucket, impairment decisions, schedules."""
from __future__ import annotations

import json

import pytest

from services.link.emulator import (Impairment, LinkError, LinkSettings, TokenBucket, load_schedule, parse_schedule,
                         schedule_to_wire, settings_at)


def test_settings_validate_and_update():
    s = LinkSettings().updated({"loss_pct": 30, "delay_ms": 100, "rate_kbit": 1000})
    assert (s.up, s.loss_pct, s.delay_ms, s.rate_kbit) == (True, 30.0, 100.0, 1000.0)
    assert s.updated({"up": False}).loss_pct == 30.0          # only the names given change
    with pytest.raises(LinkError, match="loss_pct"):
        LinkSettings(loss_pct=101)
    with pytest.raises(LinkError, match="delay_ms"):
        LinkSettings().updated({"delay_ms": -1})
    with pytest.raises(LinkError, match="unknown link setting"):
        LinkSettings().updated({"los": 3})
    with pytest.raises(LinkError, match="up"):
        LinkSettings().updated({"up": "no"})
    assert LinkSettings(delay_ms=50).effective_rto_s == pytest.approx(0.3)
    assert LinkSettings(rto_ms=1000).effective_rto_s == 1.0


def test_token_bucket_paces_to_the_rate():
    b = TokenBucket(rate_kbit=800, burst_bytes=1000)          # 100 000 bytes/s
    assert b.reserve(1000, now=0.0) == 0.0                      # the burst goes at once
    assert b.reserve(1000, now=0.0) == pytest.approx(0.01)      # then 10 ms per 1000 bytes
    assert b.reserve(1000, now=0.0) == pytest.approx(0.02)      # reservations queue up
    assert b.reserve(1000, now=1.0) == 0.0                      # refilled after a pause (capped at burst)
    t, total = 2.0, 0
    for _ in range(1000):                                       # 1 MB sent as fast as allowed: ~10 s
        t += b.reserve(1000, t)
        total += 1000
    assert total / (t - 2.0) == pytest.approx(100_000, rel=0.01)
    assert TokenBucket(0).reserve(10**9, 0.0) == 0.0            # 0 = unlimited


def test_impairment_down_drops_everything():
    imp = Impairment(LinkSettings(up=False))
    assert all(imp.packet("a", 100, 0.0).drop and imp.chunk("a", 100, 0.0).drop for _ in range(50))
    assert imp.counters["dropped_down"] == 100 and imp.counters["bytes_dropped"] == 10_000


def test_packet_loss_rate_is_the_setting_and_reproducible():
    runs = []
    for _ in range(2):
        imp = Impairment(LinkSettings(loss_pct=30), seed=7)
        runs.append([imp.packet("a", 1, float(i)).drop for i in range(10_000)])
    assert runs[0] == runs[1]                                   # same seed, same decisions
    assert sum(runs[0]) / 10_000 == pytest.approx(0.30, abs=0.02)
    other = Impairment(LinkSettings(loss_pct=30), seed=8)
    assert [other.packet("a", 1, float(i)).drop for i in range(10_000)] != runs[0]


def test_delay_jitter_keep_order_per_direction():
    imp = Impairment(LinkSettings(delay_ms=100, jitter_ms=50), seed=1)
    releases = [imp.packet("up", 1, i * 0.001).release for i in range(1000)]
    assert releases == sorted(releases)                         # never overtakes the one before
    assert all(r - i * 0.001 >= 0.05 - 1e-9 for i, r in enumerate(releases))
    assert min(r - i * 0.001 for i, r in enumerate(releases)) < 0.08
    assert imp.packet("down", 1, 0.0).release <= 0.15           # another direction has its own order


def test_chunk_loss_becomes_rto_stalls_with_backoff():
    imp = Impairment(LinkSettings(loss_pct=30, rto_ms=200), seed=3)
    delays = [imp.chunk(f"s{i}", 100, 0.0).release for i in range(20_000)]   # separate streams: no ordering
    assert not any(imp.chunk("x", 1, 0.0).drop for _ in range(100))          # a stream never loses bytes
    stalled = [d for d in delays if d > 0]
    assert len(stalled) / len(delays) == pytest.approx(0.30, abs=0.02)
    # k lost attempts stall rto·(2^k − 1): 0.2, 0.6, 1.4 s ... with probability 0.7·0.3^k
    assert set(round(d, 6) for d in stalled) <= {0.2, 0.6, 1.4, 3.0, 6.2, 12.6, 25.4, 51.0, 102.2}
    assert sum(1 for d in stalled if round(d, 6) == 0.6) / len(delays) == pytest.approx(0.7 * 0.09, abs=0.01)


def test_schedule_steps_and_flapping():
    steps = parse_schedule({"steps": [{"at": 5, "up": False}, {"at": 0, "loss_pct": 30, "delay_ms": 100},
                                      {"at": 15, "up": True, "reset": True}],
                            "flap": {"at": 20, "down_s": 2, "up_s": 2, "count": 10}})
    assert [s.at_s for s in steps[:3]] == [0, 5, 15] and steps[2].reset
    assert len(steps) == 3 + 20
    assert settings_at(steps, 4.9) == LinkSettings(loss_pct=30, delay_ms=100)
    assert not settings_at(steps, 5.0).up and settings_at(steps, 15).up
    assert not settings_at(steps, 21).up and settings_at(steps, 22.5).up and not settings_at(steps, 24.1).up
    assert settings_at(steps, 100).up                            # a flap ends up
    assert parse_schedule(schedule_to_wire(steps)) == steps      # what the CLI posts is what it read


@pytest.mark.parametrize("bad, message", [
    ({"steps": [{"up": False}]}, "at"),
    ({"steps": [{"at": -1}]}, "at"),
    ({"steps": [{"at": 1, "speed": 3}]}, "unknown link setting"),
    ({"steps": [{"at": 1, "loss_pct": 200}]}, "loss_pct"),
    ({"flap": {"down_s": 2}}, "flap"),
    ({"flap": {"down_s": 0, "up_s": 1, "count": 1}}, "flap"),
    ({"outage": 3}, "unknown key"),
    ("down", "schedule"),
])
def test_bad_schedules_are_refused_with_the_field(bad, message):
    with pytest.raises(LinkError, match=message):
        parse_schedule(bad)


def test_schedule_files_toml_and_json(tmp_path):
    toml = tmp_path / "outage.toml"
    toml.write_text('[[steps]]\nat = 0\nrate_kbit = 1000\n\n[[steps]]\nat = 10\nup = false\n\n'
                    '[[steps]]\nat = 20\nup = true\n')
    js = tmp_path / "flap.json"
    js.write_text(json.dumps({"flap": {"down_s": 2, "up_s": 2, "count": 3}}))
    assert not settings_at(load_schedule(toml), 12).up and settings_at(load_schedule(toml), 12).rate_kbit == 1000
    assert len(load_schedule(js)) == 6
    (tmp_path / "bad.json").write_text("{nope")
    with pytest.raises(LinkError, match="bad.json"):
        load_schedule(tmp_path / "bad.json")
