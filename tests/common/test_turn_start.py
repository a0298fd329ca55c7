"""``tod_common.maneuver.TurnStart``: the one "the operator starts a turn" rule.

Its three users (the MITM's ``turn_start``/``mid_turn`` triggers, the detector's anchor of the
turn-signature window and the lab's ``turn_gates``) had their own copies of the rule. The copies
are kept below, verbatim in behaviour, as the specification: on random steering series the users
must do exactly what they did before (the committed datasets' attacks fire on the sample the old
trigger chose).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tod_common.maneuver import STRAIGHT_DEG, TURN_DEG, Maneuver, TurnStart
from tod_detector import events
from tod_detector.physics_stage import TurnSignatureStage
from tod_detector.reference import RefIntersection
from tod_detector.turn_model import TurnClassifier, shipped
from tod_lab.residual_eval import turn_gates
from tod_lab.simulate import SimSpec, Trace
from tod_mitm_proxy.attacks import AttackSpec, Trigger, TriggerKind, _TriggerDetector, apply_to_series
from tod_operator_sim.mission import generate_mission
from tod_proto import codec, tod_pb2

KINDS: tuple[TriggerKind, ...] = ("turn_start", "mid_turn")
SETTINGS = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# --- the old implementations (the specification) -------------------------------------------------------


def old_mitm_trigger_index(kind: str, straight: float, turn: float, drop: float, t_gate: float | None,
                           t: Sequence[float], alpha: Sequence[float]) -> int:
    """The MITM's ``_TriggerDetector`` before the merge: first sample at which a
    ``turn_start``/``mid_turn`` attack fires, or -1."""
    was_straight = in_turn = False
    peak = 0.0
    for k, (tk, a) in enumerate(zip(t, alpha, strict=True)):
        if t_gate is not None and tk < t_gate:
            continue
        mag = abs(a)
        if not in_turn:
            if mag < straight:
                was_straight = True
                continue
            if was_straight and mag >= turn:
                if kind == "turn_start":
                    return k
                in_turn = True
                peak = mag
            continue
        if mag > peak:
            peak = mag
            continue
        if mag <= (1.0 - drop) * peak:
            return k
    return -1


class OldTurnStart:
    """``tod_common.maneuver.TurnStart`` before the merge (no re-arm: once armed it fires on every
    sample at or above ``turn_deg``; the detector used a fresh one per gate, up to its first fire)."""

    def __init__(self, straight_deg: float = 20.0, turn_deg: float = 60.0) -> None:
        self.straight_deg, self.turn_deg = straight_deg, turn_deg
        self._was_straight = False

    def update(self, alpha_deg: float) -> bool:
        mag = abs(alpha_deg)
        if mag < self.straight_deg:
            self._was_straight = True
            return False
        return self._was_straight and mag >= self.turn_deg


def old_detector_anchor(t_gate: float, t: Sequence[float], alpha: Sequence[float]) -> float | None:
    """Where the old detector anchored the window: the first command not before the gate at which
    a fresh old ``TurnStart`` fires."""
    ts = OldTurnStart()
    for tk, a in zip(t, alpha, strict=True):
        if tk < t_gate:
            continue
        if ts.update(a):
            return tk
    return None


def old_turn_gates(t: Sequence[float], sw: Sequence[float], straight_deg: float = 20.0,
                   turn_deg: float = 60.0) -> list[float]:
    """``tod_lab.residual_eval.turn_gates`` before the merge, on (t_sim, steering) pairs."""
    gates: list[float] = []
    last_straight: float | None = None
    in_turn = False
    for tk, a in zip(t, sw, strict=True):
        mag = abs(a)
        if mag < straight_deg:
            last_straight = tk
            in_turn = False
        elif mag >= turn_deg and not in_turn and last_straight is not None:
            gates.append(last_straight)
            in_turn = True
    return gates


# --- strategies ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Series:
    straight: float
    turn: float
    t: list[float]
    alpha: list[float]


def _near(x: float) -> list[float]:
    return [x, -x, math.nextafter(x, math.inf), math.nextafter(x, -math.inf),
            -math.nextafter(x, math.inf), -math.nextafter(x, -math.inf)]


@st.composite
def thresholds(draw: st.DrawFn) -> tuple[float, float]:
    if draw(st.booleans()):
        return STRAIGHT_DEG, TURN_DEG
    straight = draw(st.floats(0.0, 539.0))
    turn = draw(st.floats(straight, 540.0).filter(lambda v: v > straight and v > 0.0))
    return straight, turn


@st.composite
def series(draw: st.DrawFn, defaults_only: bool = False) -> Series:
    """A steering series that crosses the thresholds often (values on and next to them, random
    walks, jumps, NaN/inf) and its sample times."""
    straight, turn = (STRAIGHT_DEG, TURN_DEG) if defaults_only else draw(thresholds())
    edges = [0.0, *_near(straight), *_near(turn), 0.5 * (straight + turn), 1.5 * turn, 540.0, -540.0]
    edges += [math.nan, math.inf, -math.inf]
    value = st.one_of(st.sampled_from(edges), st.floats(-600.0, 600.0))
    if draw(st.booleans()):
        alpha = draw(st.lists(value, max_size=120))
    else:  # a random walk: turns with a peak and a return, as a driver steers
        steps = draw(st.lists(st.floats(-0.5 * turn - 5.0, 0.5 * turn + 5.0), max_size=200))
        alpha, a = [], 0.0
        for s in steps:
            a = max(-540.0, min(540.0, a + s))
            alpha.append(a)
    n = len(alpha)
    if draw(st.booleans()):
        t = [round(0.1 * (k + 1), 3) for k in range(n)]
    else:  # out of order, repeated and non-finite times, as a relay may see
        t = draw(st.lists(st.one_of(st.floats(0.0, 20.0), st.just(math.nan)), min_size=n, max_size=n))
    return Series(straight, turn, t, alpha)


def _gate(data: st.DataObject, s: Series) -> float | None:
    choices: list[float | None] = [None, 0.0, *[x for x in s.t if math.isfinite(x)]]
    return data.draw(st.one_of(st.sampled_from(choices), st.floats(0.0, 25.0)))


# --- the MITM triggers -----------------------------------------------------------------------------------


@SETTINGS
@given(s=series(), kind=st.sampled_from(KINDS), drop=st.floats(0.01, 0.99),
       data=st.data())
def test_the_mitm_trigger_detector_fires_on_the_same_sample_as_before(
        s: Series, kind: TriggerKind, drop: float, data: st.DataObject) -> None:
    gate = _gate(data, s)
    trig = Trigger(kind=kind, t_sim=gate, straight_threshold_deg=s.straight,
                   turn_threshold_deg=s.turn, peak_drop_frac=drop)
    det = _TriggerDetector(trig)
    fired = next((k for k, (tk, a) in enumerate(zip(s.t, s.alpha, strict=True)) if det.fires(tk, a)), -1)
    assert fired == old_mitm_trigger_index(kind, s.straight, s.turn, drop, gate, s.t, s.alpha)


@SETTINGS
@given(s=series(), kind=st.sampled_from(KINDS), drop=st.floats(0.01, 0.99),
       data=st.data())
def test_an_attack_over_a_series_starts_on_the_same_sample_as_before(
        s: Series, kind: TriggerKind, drop: float, data: st.DataObject) -> None:
    """Through the engine, as the relay and the dataset builder run it (it skips non-finite samples)."""
    gate = _gate(data, s)
    spec = AttackSpec(vehicle_id="v", profile="pulse", magnitude_deg=100.0, duration_s=2.0,
                      trigger=Trigger(kind=kind, t_sim=gate, straight_threshold_deg=s.straight,
                                      turn_threshold_deg=s.turn, peak_drop_frac=drop))
    _, active = apply_to_series(spec, s.t, s.alpha)
    ok = [math.isfinite(tk) and math.isfinite(a) for tk, a in zip(s.t, s.alpha, strict=True)]
    idx = [k for k in range(len(ok)) if ok[k]]
    old = old_mitm_trigger_index(kind, s.straight, s.turn, drop, gate,
                                 [s.t[k] for k in idx], [s.alpha[k] for k in idx])
    expected = -1 if old < 0 else idx[old]
    assert (active.index(True) if True in active else -1) == expected


def test_the_trigger_defaults_are_the_turn_start_defaults() -> None:
    trig = Trigger(kind="turn_start")
    assert (trig.straight_threshold_deg, trig.turn_threshold_deg) == (STRAIGHT_DEG, TURN_DEG) == (20.0, 60.0)


# --- the detector's anchor -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def turn_model() -> TurnClassifier:
    return shipped("D")  # the shipped model of ev4's feature set (its windows are never classified here)


def _telemetry(t: float) -> tod_pb2.Telemetry:
    msg = tod_pb2.Telemetry(header=codec.header("v", 1, t), config=tod_pb2.DRIVETRAIN_CONFIG_EV4)
    for _ in range(4):
        msg.motors.add()
    return msg


@SETTINGS
@given(s=series(defaults_only=True), data=st.data())
def test_the_detector_anchors_the_turn_window_where_it_did(
        turn_model: TurnClassifier, s: Series, data: st.DataObject) -> None:
    st_ = TurnSignatureStage({"D": turn_model})  # a fresh stage per example
    gate = data.draw(st.one_of(st.sampled_from([0.0, *[x for x in s.t if math.isfinite(x)]]), st.floats(0.0, 25.0)))
    st_.on_telemetry("v", "ev4", events.telemetry(_telemetry(0.0)))
    st_.approach("v", RefIntersection("I01", 0.0, 0.0, 48.0, 11.0, Maneuver.LEFT, 10.0, 5.0, 1, 0.0), gate)
    for tk, a in zip(s.t, s.alpha, strict=True):
        st_.on_command("v", tk, a)
    pending = st_.vehicles["v"].pending
    old = old_detector_anchor(gate, s.t, s.alpha)
    assert [p.t_center for p in pending] == pytest.approx([] if old is None else [old], nan_ok=True)


@SETTINGS
@given(s=series(), data=st.data())
def test_a_fresh_turn_start_first_fires_where_the_old_one_did(s: Series, data: st.DataObject) -> None:
    old, new = OldTurnStart(s.straight, s.turn), TurnStart(s.straight, s.turn)
    first_old = next((k for k, a in enumerate(s.alpha) if old.update(a)), -1)
    first_new = next((k for k, a in enumerate(s.alpha) if new.update(a)), -1)
    assert first_new == first_old


# --- the lab's turn gates --------------------------------------------------------------------------------

_SPEC = SimSpec(mission=generate_mission(3, "sim-1"))


def _trace(t: Sequence[float], sw: Sequence[float]) -> Trace:
    return Trace(spec=_SPEC, sent=[tod_pb2.ControlCommand(header=codec.header("sim-1", k, tk), steering_wheel_deg=a)
                                   for k, (tk, a) in enumerate(zip(t, sw, strict=True))])


@SETTINGS
@given(s=series())
def test_turn_gates_are_the_same_as_before(s: Series) -> None:
    tr = _trace(s.t, s.alpha)
    ts = [c.header.t_sim for c in tr.sent]
    assert turn_gates(tr, s.straight, s.turn) == pytest.approx(old_turn_gates(ts, s.alpha, s.straight, s.turn),
                                                                nan_ok=True)
    assert turn_gates(tr) == pytest.approx(old_turn_gates(ts, s.alpha), nan_ok=True)


# --- TurnStart itself ------------------------------------------------------------------------------------


@SETTINGS
@given(s=series())
def test_turn_start_fires_once_per_turn_and_reports_the_last_straight_time(s: Series) -> None:
    """Against a direct statement of the rule: a fire needs a straight sample since the previous fire."""
    ts = TurnStart(s.straight, s.turn)
    straight_since_fire, last_t = False, None
    for tk, a in zip(s.t, s.alpha, strict=True):
        fired = ts.update(a, tk)
        if abs(a) < s.straight:
            straight_since_fire, last_t = True, tk
            assert not fired
        else:
            assert fired == (straight_since_fire and abs(a) >= s.turn)
            if fired:
                straight_since_fire = False
        assert ts.armed == straight_since_fire
        assert repr(ts.last_straight_t) == repr(last_t)  # the same float (NaN included) or None


def test_turn_start_examples() -> None:
    ts = TurnStart()
    assert not ts.armed and ts.last_straight_t is None
    fires = [ts.update(a, 0.1 * k) for k, a in enumerate([70.0, 10.0, 30.0, 60.0, 90.0, 65.0, 30.0, 19.9, -60.0])]
    assert fires == [False, False, False, True, False, False, False, False, True]
    assert ts.last_straight_t == pytest.approx(0.7)
    assert not ts.armed
    assert not ts.update(math.nan) and not ts.armed
    assert not ts.update(5.0) and ts.armed and ts.last_straight_t is None  # a sample without a time
    assert ts.update(-math.inf)


@pytest.mark.parametrize(("straight", "turn"), [(20.0, 20.0), (60.0, 20.0), (-1.0, 60.0), (math.nan, 60.0),
                                                (20.0, math.inf)])
def test_turn_start_rejects_bad_thresholds(straight: float, turn: float) -> None:
    with pytest.raises(ValueError, match="straight_deg < turn_deg"):
        TurnStart(straight, turn)
