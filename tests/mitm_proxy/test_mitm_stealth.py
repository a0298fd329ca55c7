"""Stealth rewriting (pure): echo restored by seq, feedback corrected by the lagged offset."""

from __future__ import annotations

import math

import pytest

from tod_mitm_proxy.stealth import ACTUATOR_TAU_S, FirstOrderLag, StealthRewriter


def test_first_order_lag_exact_step_response() -> None:
    lag = FirstOrderLag(0.12)
    ys = [lag.step(10.0, 0.1) for _ in range(5)]
    for k, y in enumerate(ys, start=1):
        assert y == pytest.approx(10.0 * (1.0 - math.exp(-0.1 * k / 0.12)), rel=1e-12)
    with pytest.raises(ValueError):
        FirstOrderLag(0.0)


def test_echo_restored_and_feedback_corrected_through_lag() -> None:
    rw = StealthRewriter()
    # commands 10..29 modified by +90 deg (operator at 5 deg)
    for seq in range(10, 30):
        rw.record(seq, 5.0, 95.0)
    y = 0.0
    a = 1.0 - math.exp(-0.1 / ACTUATOR_TAU_S)
    t = 1.0
    for seq in range(10, 30):
        t += 0.1
        # the vehicle executes seq, its actuator lags towards 95
        out = rw.rewrite(t, seq, 95.0, 80.0)
        y += a * (90.0 - y)
        assert out.changed
        assert out.echo_sw_deg == 5.0
        assert out.feedback_sw_deg == pytest.approx(80.0 - y, abs=1e-9)


def test_after_window_decays_then_idle_and_untouched() -> None:
    rw = StealthRewriter()
    rw.record(1, 0.0, 50.0)
    t = 0.0
    rw.rewrite(t, 1, 50.0, 20.0)
    y = rw.lag_deg
    assert y > 0.0
    changed = []
    for seq in range(2, 40):
        t += 0.1
        out = rw.rewrite(t, seq, 3.0, 7.0)
        y *= math.exp(-0.1 / ACTUATOR_TAU_S)
        if out.changed:
            assert out.echo_sw_deg == 3.0  # an unmodified command's echo is never touched
            assert out.feedback_sw_deg == pytest.approx(7.0 - y, abs=1e-9)
        else:
            assert (out.echo_sw_deg, out.feedback_sw_deg) == (3.0, 7.0)
        changed.append(out.changed)
    # a contiguous run of corrections, then untouched forever
    first_idle = changed.index(False)
    assert all(changed[:first_idle]) and not any(changed[first_idle:])
    assert rw.idle


def test_unknown_seq_is_untouched() -> None:
    rw = StealthRewriter()
    out = rw.rewrite(0.0, 123, 42.0, 41.0)
    assert not out.changed and out.echo_sw_deg == 42.0 and out.feedback_sw_deg == 41.0


def test_seq_memory_is_bounded_and_forgets_passed_commands() -> None:
    rw = StealthRewriter(max_seq_memory=8)
    for seq in range(100):
        rw.record(seq, 0.0, 1.0)
    assert rw.lookup(91) is None and rw.lookup(92) is not None
    rw.rewrite(0.0, 95, 1.0, 1.0)
    assert rw.lookup(94) is None and rw.lookup(95) is not None
