"""Pure helpers shared by the services: geometry, maneuvers, sequences, pacing, bad-input accounting."""

from __future__ import annotations

import logging
import math

import pytest
from prometheus_client import CollectorRegistry, generate_latest

from tod_common.badinput import ErrorLog, RejectCounter, Throttle
from tod_common.clock import Pacer
from tod_common.geo import DEFAULT_ORIGIN, wrap_angle
from tod_common.maneuver import (
    Maneuver,
    Pose,
    approach_passage,
    classify_heading_change,
    net_heading_change_deg,
    passages_through,
)
from tod_common.seq import SeqTracker


@pytest.mark.parametrize(
    ("dpsi", "expected"),
    [(0.0, Maneuver.STRAIGHT), (44.9, Maneuver.STRAIGHT), (-44.9, Maneuver.STRAIGHT), (45.0, Maneuver.LEFT),
     (90.0, Maneuver.LEFT), (-90.0, Maneuver.RIGHT), (134.9, Maneuver.LEFT), (-134.9, Maneuver.RIGHT),
     (135.0, Maneuver.UTURN), (-180.0, Maneuver.UTURN), (200.0, Maneuver.UTURN)],
)
def test_classify_heading_change(dpsi: float, expected: Maneuver) -> None:
    assert classify_heading_change(dpsi) == expected


def test_classify_rejects_nan() -> None:
    with pytest.raises(ValueError):
        classify_heading_change(float("nan"))


def test_heading_change_unwraps_across_180() -> None:
    # a left U-turn from heading 170 deg through +-180 to -10 deg (= 350 deg)
    series = [math.radians(d) for d in (170, 178, -178, -170, -90, -10)]
    assert net_heading_change_deg(series) == pytest.approx(180.0)
    # a right turn from -170 deg to +100 deg crosses the wrap the other way
    series = [math.radians(d) for d in (-170, -178, 178, 100)]
    assert net_heading_change_deg(series) == pytest.approx(-90.0)


def _arc_turn(left: bool) -> list[Pose]:
    """Drive east along y=0 to x=-10, then a 90 deg arc of radius 10 around (0,0) area, then north/south."""
    poses: list[Pose] = []
    t = 0.0
    for x in range(-100, -10, 2):
        poses.append(Pose(t, float(x), 0.0, 0.0))
        t += 0.1
    sign = 1.0 if left else -1.0
    for k in range(1, 16):
        a = k / 15 * math.pi / 2
        poses.append(Pose(t, -10 + 10 * math.sin(a), sign * 10 * (1 - math.cos(a)), sign * a))
        t += 0.1
    for y in range(12, 100, 2):
        poses.append(Pose(t, 0.0, sign * y, sign * math.pi / 2))
        t += 0.1
    return poses


@pytest.mark.parametrize(("left", "expected"), [(True, Maneuver.LEFT), (False, Maneuver.RIGHT)])
def test_passages_classify_turns(left: bool, expected: Maneuver) -> None:
    poses = _arc_turn(left)
    ps = passages_through(poses, 0.0, 0.0, 25.0)
    assert len(ps) == 1
    assert ps[0].maneuver == expected
    assert approach_passage(poses, 0.0, 0.0, 25.0, 0.0) is not None
    # entered from the east side (heading west) is not the route's approach
    assert approach_passage(poses, 0.0, 0.0, 25.0, math.pi) is None


def test_seq_tracker_counts_gaps_and_reordering() -> None:
    s = SeqTracker()
    for q in (0, 1, 2, 5, 6, 4, 7, 10):
        s.observe(q)
    assert (s.received, s.gaps, s.missing, s.out_of_order) == (8, 2, 4, 1)


def test_geo_round_trip() -> None:
    for x, y in ((0.0, 0.0), (1234.5, -987.25), (-5000.0, 4000.0)):
        lon, lat = DEFAULT_ORIGIN.to_lonlat(x, y)
        bx, by = DEFAULT_ORIGIN.to_xy(lon, lat)
        assert (bx, by) == pytest.approx((x, y), abs=1e-6)


def test_wrap_angle() -> None:
    assert wrap_angle(math.pi) == pytest.approx(math.pi)
    assert wrap_angle(-math.pi) == pytest.approx(math.pi)
    assert wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)


def test_pacer_reports_lag_and_does_not_burst() -> None:
    now = [0.0]
    slept: list[float] = []

    def sleep(d: float) -> None:
        slept.append(d)
        now[0] += d

    p = Pacer(0.1, clock=lambda: now[0], sleep=sleep)
    assert p.wait() == pytest.approx(0.0)
    now[0] += 0.13  # the loop body took too long
    assert p.wait() == pytest.approx(0.03)
    now[0] += 5.0  # far behind: schedule resets instead of bursting
    p.wait()
    assert p.wait() == pytest.approx(0.0)
    assert slept[-1] == pytest.approx(0.1)


def test_reject_counter_counts_every_message_but_logs_once(caplog: pytest.LogCaptureFixture) -> None:
    reg = CollectorRegistry()
    rc = RejectCounter(reg, "tod_test_rejected_messages_total", logging.getLogger("t"), interval_s=60.0)
    with caplog.at_level(logging.WARNING):
        for _ in range(100):
            rc.reject("malformed", "x")
        rc.reject("non_finite", "y")
    assert rc.count("malformed") == 100
    assert reg.get_sample_value("tod_test_rejected_messages_total", {"reason": "non_finite"}) == 1.0
    assert len(caplog.records) == 2


def test_known_reasons_and_places_exist_at_zero_before_the_first_event() -> None:
    reg = CollectorRegistry()
    rc = RejectCounter(reg, "tod_test_rejected_messages_total", logging.getLogger("t"), reasons=("malformed", "auth"))
    errors = ErrorLog(reg, "tod_test_internal_errors_total", logging.getLogger("t"), wheres=("tick", "cmd/vehicle"))
    text = generate_latest(reg).decode()
    for line in ('tod_test_rejected_messages_total{reason="malformed"} 0.0',
                 'tod_test_rejected_messages_total{reason="auth"} 0.0',
                 'tod_test_internal_errors_total{where="tick"} 0.0',
                 'tod_test_internal_errors_total{where="cmd/vehicle"} 0.0'):
        assert line in text.splitlines(), line
    rc.reject("auth")
    errors.report("tick", ValueError("x"))
    rc.declare(["auth", "overflow"])  # declaring again keeps the count
    errors.declare(["tick"])
    assert (rc.count("auth"), rc.count("overflow"), errors.count("tick")) == (1.0, 0.0, 1.0)
    bare = CollectorRegistry()  # without reasons nothing is made up
    RejectCounter(bare, "tod_bare_rejected_messages_total", logging.getLogger("t"))
    assert "reason=" not in generate_latest(bare).decode()


def test_write_auth_refusal_reasons_exist_at_zero() -> None:
    from tod_common.tokens import REASONS, TokenConfig, WriteAuth

    reg = CollectorRegistry()
    WriteAuth("test", TokenConfig(token=b"a-token-of-enough-length-0123456789", source="test"), reg)
    lines = generate_latest(reg).decode().splitlines()
    for reason in REASONS:
        assert f'tod_test_http_auth_failures_total{{reason="{reason}"}} 0.0' in lines, reason


def test_error_log_logs_once_per_cause_per_interval_with_the_count(caplog: pytest.LogCaptureFixture) -> None:
    reg = CollectorRegistry()
    errors = ErrorLog(reg, "tod_test_internal_errors_total", logging.getLogger("t"), interval_s=60.0)
    with caplog.at_level(logging.ERROR):
        for _ in range(1000):
            errors.report("check.residual", OverflowError("x"))
        errors.report("check.residual", ZeroDivisionError("y"))  # another cause at the same place: logged
        errors.report("sweep", OverflowError("z"))
    assert errors.count("check.residual") == 1001
    assert reg.get_sample_value("tod_test_internal_errors_total", {"where": "sweep"}) == 1.0
    assert len(caplog.records) == 3
    assert caplog.records[0].exc_info is not None


def test_throttle_reports_what_it_held_back_and_stays_bounded() -> None:
    now = [0.0]
    t = Throttle(10.0, clock=lambda: now[0])
    assert t.admit("a") == (True, 0)
    assert t.admit("a") == (False, 0)
    assert t.admit("a") == (False, 0)
    now[0] = 11.0
    assert t.admit("a") == (True, 2)
    for i in range(10_000):
        t.admit(f"cause-{i}")
    assert len(t._last) <= 256


def test_gps_noise_at_the_zone_boundary_does_not_split_a_passage() -> None:
    poses = _arc_turn(True)
    # a noisy fix that jumps just outside the radius while entering
    k = next(i for i, p in enumerate(poses) if math.hypot(p.x, p.y) <= 25.0)
    jumped = Pose(poses[k + 1].t_sim, -26.0, 0.0, 0.0)
    noisy = [*poses[: k + 1], jumped, *poses[k + 2 :]]
    ps = passages_through(noisy, 0.0, 0.0, 25.0)
    assert [p.maneuver for p in ps] == [Maneuver.LEFT]
