"""Real-time control periods without ROS (blind_planner.cores.realtime, docs/ARCHITECTURE.md §3)."""

import numpy as np
import pytest

from blind_planner.cores.realtime import LatencyStats, PeriodAssembler

P = 50_000_000


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def assembler(wait_s: float = 0.02):
    clock = FakeClock()
    return PeriodAssembler(P, wait_s, clock), clock


def test_period_0_waits_for_both_ticks_without_a_deadline():
    pa, clock = assembler()
    pa.begin(0)
    pa.add_gate_tick(0, True, [0.0, 0.0])
    clock.t += 10.0                                   # far past the deadline: still waiting (arming)
    assert pa.due(lambda pose: False) is None
    pa.add_identification_tick(0, None)
    period = pa.due()
    assert period.complete
    pa.done(period)
    assert pa.counters()["periods"] == 0               # the arming wait is not a control latency


def test_a_period_is_commanded_as_soon_as_both_ticks_are_in():
    pa, clock = assembler()
    assert pa.begin(P) and pa.deadline_s() == pytest.approx(100.02)
    pa.add_gate_tick(P, True, [1.0, 2.0])
    assert pa.due() is None                           # identification tick 0 not in, deadline not reached
    pa.add_identification_tick(P, [0.5, -0.5])
    clock.t += 0.004
    period = pa.due()
    assert period.complete and period.observed and period.pose.tolist() == [1.0, 2.0]
    assert period.excitation_u.tolist() == [0.5, -0.5]
    pa.done(period)
    assert pa.counters()["periods"] == 1 and pa.counters()["p50_ms"] == pytest.approx(4.0)
    assert pa.counters()["forced"] == 0 and pa.due() is None
    pa.add_gate_tick(P, True, [9.0, 9.0])             # a late repeat of a commanded period: ignored
    assert pa.due() is None and pa.current is None


def test_at_the_deadline_the_period_goes_with_what_it_has():
    pa, clock = assembler()
    pa.begin(0)
    pa.add_gate_tick(0, True, [0.0, 0.0])
    pa.add_identification_tick(0, [1.0, 1.0])
    pa.done(pa.due())
    pa.begin(P)                                       # /clock of step 1; only the gate's tick comes
    pa.add_gate_tick(P, False, None)
    clock.t += 0.019
    assert pa.due() is None
    clock.t += 0.002                                  # past the 20 ms deadline
    period = pa.due()
    assert not period.complete and period.gate_tick and not period.identification_tick
    assert not period.observed and period.pose is None
    assert period.excitation_u.tolist() == [1.0, 1.0]   # the newest request stands
    pa.done(period)
    pa.begin(2 * P)                                   # nothing at all arrives for step 2
    clock.t += 0.05
    period = pa.due()
    assert period.stamp == 2 * P and not period.gate_tick and period.pose is None
    pa.done(period)
    assert pa.counters()["forced"] == 2


def test_a_period_not_commanded_before_the_next_begins_is_skipped_not_queued():
    pa, clock = assembler()
    pa.begin(0)
    pa.add_gate_tick(0, True, [0.0, 0.0])
    assert pa.begin(P) and pa.current == P             # step 0 never commanded
    assert not pa.begin(0)                            # older stamps do not come back
    pa.add_gate_tick(P, True, [1.0, 0.0])
    pa.add_identification_tick(P, None)
    period = pa.due()
    assert period.stamp == P and period.excitation_u is None
    pa.done(period)
    assert pa.skipped == 1
    with pytest.raises(RuntimeError):
        pa.done(period)                               # a period is closed once


def test_latency_percentiles():
    stats = LatencyStats()
    for v in np.linspace(0.001, 0.100, 100):
        stats.add(float(v))
    s = stats.summary()
    assert s["periods"] == 100 and s["max_ms"] == pytest.approx(100.0)
    assert s["p50_ms"] == pytest.approx(50.5) and 98.0 < s["p99_ms"] <= 100.0
    assert LatencyStats().summary()["p50_ms"] is None


def test_the_gate_tick_is_enough_when_no_identification_is_under_way():
    pa, clock = assembler()
    pa.begin(P)
    pa.add_gate_tick(P, True, [1.0, 1.0])
    seen = []

    def needs(pose):
        seen.append(pose.tolist())
        return False

    period = pa.due(needs)
    assert period is not None and period.complete and not period.identification_tick
    assert seen == [[1.0, 1.0]]
    pa.done(period)
    assert pa.forced == 0
    pa.begin(2 * P)
    pa.add_gate_tick(2 * P, True, [1.0, 1.0])
    assert pa.due(lambda pose: True) is None          # identifying: waits for the identification tick
    clock.t += 0.03
    period = pa.due(lambda pose: True)
    assert not period.complete                        # went at the deadline without it
    pa.done(period)
    assert pa.forced == 1
    pa.add_identification_tick(2 * P, [0.2, 0.2])     # too late for its period, but the newest request
    assert pa.identifying
