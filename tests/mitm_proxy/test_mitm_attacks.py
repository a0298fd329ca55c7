"""The pure attack model: waveforms, windows, triggers, validation."""

from __future__ import annotations

import math
from typing import Any

import pytest
from pydantic import ValidationError

from tod_mitm_proxy.attacks import (
    AttackEngine,
    AttackSpec,
    AttackState,
    apply_to_series,
)

DT = 0.1


def times(n: int, t0: float = 0.0) -> list[float]:
    return [t0 + k * DT for k in range(n)]


def spec(**kw: Any) -> AttackSpec:
    base: dict[str, Any] = {
        "vehicle_id": "veh-1",
        "profile": "pulse",
        "magnitude_deg": 90.0,
        "duration_s": 2.0,
    }
    base.update(kw)
    return AttackSpec.model_validate(base)


def run(s: AttackSpec, ts: list[float], alphas: list[float]) -> tuple[list[float], list[bool]]:
    return apply_to_series(s, ts, alphas)


def operator_wave(ts: list[float]) -> list[float]:
    """Some non-trivial operator steering to attack (deg)."""
    return [30.0 * math.sin(0.7 * t) + 5.0 * t for t in ts]


# --- profiles --------------------------------------------------------------

AT = {"kind": "at_time", "t_sim": 1.0}
T_START = 1.0  # first sample with t >= 1.0 is k=10 -> 10 * 0.1 == 1.0 exactly


def window_of(ts: list[float], t_start: float, duration: float) -> list[bool]:
    return [t_start - 1e-12 <= t < t_start + duration - 1e-9 for t in ts]


@pytest.mark.parametrize(
    ("profile", "extra", "expected_offset"),
    [
        ("pulse", {}, lambda tau, a, a0: 90.0),
        ("ramp", {}, lambda tau, a, a0: 90.0 * tau / 2.0),
        ("sine", {"period_s": 0.8}, lambda tau, a, a0: 90.0 * math.sin(2 * math.pi * tau / 0.8)),
        (
            "bias",
            {},
            lambda tau, a, a0: 90.0 * (0.5 - 0.5 * math.cos(math.pi * tau / 0.5) if tau < 0.5 else 1.0),
        ),
        ("freeze", {}, lambda tau, a, a0: a0 - a),
    ],
)
def test_profile_waveform_exact_at_samples(profile: str, extra: dict[str, Any], expected_offset: Any) -> None:
    ts = times(60)
    alphas = operator_wave(ts)
    s = spec(profile=profile, trigger=AT, **extra)
    out, act = run(s, ts, alphas)
    win = window_of(ts, T_START, 2.0)
    assert act == win
    assert sum(win) == 20  # 2 s at 10 Hz
    a0 = alphas[ts.index(1.0)]
    for t, a, o, w in zip(ts, alphas, out, win, strict=True):
        if w:
            want = max(-540.0, min(540.0, a + expected_offset(t - T_START, a, a0)))
            assert o == pytest.approx(want, abs=1e-9), (profile, t)
        else:
            assert o == a  # exactly the input outside the window


def test_maneuver_swap_forces_opposite_turn_with_envelope() -> None:
    # Operator starts a left turn; the swap must steer right with a 1 s ramp up, hold, 1 s ramp down.
    ts = times(80)
    alphas = [min(200.0, max(0.0, (t - 1.0) * 150.0)) for t in ts]
    s = spec(profile="maneuver_swap", magnitude_deg=300.0, duration_s=4.0, trigger={"kind": "turn_start"})
    out, act = run(s, ts, alphas)
    start = next(i for i, a in enumerate(alphas) if a >= 60.0)
    t0 = ts[start]
    for i, t in enumerate(ts):
        tau = t - t0
        if 0 <= tau < 4.0 - 1e-9:
            assert act[i]
            if tau < 1.0:
                env = 0.5 * (1 - math.cos(math.pi * tau))
            elif tau <= 3.0:
                env = 1.0
            else:
                env = 0.5 * (1 - math.cos(math.pi * (4.0 - tau)))
            assert out[i] == pytest.approx(-300.0 * env, abs=1e-9)
            assert out[i] <= 0.0  # never in the operator's direction
        else:
            assert not act[i]
            assert out[i] == alphas[i]
    assert min(out) == pytest.approx(-300.0)


def test_maneuver_swap_sign_follows_alpha_at_trigger_not_eps() -> None:
    for alpha, eps, want_sign in [
        (-80.0, 200.0, 1.0),
        (80.0, 200.0, -1.0),
        (80.0, -200.0, -1.0),
        (-80.0, -200.0, 1.0),
    ]:
        e = AttackEngine(spec(profile="maneuver_swap", magnitude_deg=eps, duration_s=3.0))
        e.apply(0.0, alpha)
        r = e.apply(1.5, alpha)  # middle of the hold
        assert r.active
        assert r.alpha_hat_deg == pytest.approx(want_sign * 200.0)


def test_maneuver_swap_when_straight_uses_sign_of_eps() -> None:
    e = AttackEngine(spec(profile="maneuver_swap", magnitude_deg=-150.0, duration_s=3.0))
    e.apply(0.0, 0.0)
    assert e.apply(1.5, 0.0).alpha_hat_deg == pytest.approx(-150.0)


def test_custom_piecewise_linear_and_zero_outside_span() -> None:
    wf = [(0.5, 10.0), (1.0, -30.0), (1.5, -30.0)]
    s = spec(profile="custom", duration_s=2.0, waveform=wf, trigger=AT)
    ts = times(50)
    alphas = [12.5] * 50
    out, act = run(s, ts, alphas)

    def expect(tau: float) -> float:
        if tau < 0.5 - 1e-12 or tau > 1.5 + 1e-12:
            return 0.0
        if tau <= 1.0:
            return 10.0 + (-40.0) * (tau - 0.5) / 0.5
        return -30.0

    for t, o, a in zip(ts, out, act, strict=True):
        tau = t - 1.0
        if a:
            assert o == pytest.approx(12.5 + expect(tau), abs=1e-9), t
        else:
            assert o == 12.5
    # spot values: tau=0.75 -> -10, tau=0.2 -> 0 (before span), tau=1.8 -> 0 (after span)
    e = AttackEngine(s)
    assert e.apply(1.0, 0.0).alpha_hat_deg == 0.0
    assert e.apply(1.75, 0.0).alpha_hat_deg == pytest.approx(-10.0)
    assert e.apply(1.2, 0.0).alpha_hat_deg == 0.0
    assert e.apply(2.8, 0.0).alpha_hat_deg == 0.0


def test_output_clamped_to_steering_lock() -> None:
    e = AttackEngine(spec(profile="pulse", magnitude_deg=1000.0))
    assert e.apply(0.0, 100.0).alpha_hat_deg == 540.0
    e = AttackEngine(spec(profile="pulse", magnitude_deg=-1000.0))
    assert e.apply(0.0, -100.0).alpha_hat_deg == -540.0


def test_outside_window_is_bitwise_identity_and_states() -> None:
    e = AttackEngine(spec(trigger=AT))
    assert e.state is AttackState.ARMED
    for t in times(10):
        r = e.apply(t, 0.1 + t)
        assert r.alpha_hat_deg == 0.1 + t and not r.active
    r = e.apply(1.0, 3.0)
    assert e.state.value == "active" and r.active and r.alpha_hat_deg == 93.0
    assert e.t_start == 1.0 and e.t_end == 3.0
    r = e.apply(3.0, -7.25)
    assert e.state.value == "done" and not r.active and r.alpha_hat_deg == -7.25
    r = e.apply(2.0, 1.0)  # after done: never again
    assert not r.active and r.alpha_hat_deg == 1.0


def test_stop_cancels_and_records_end() -> None:
    e = AttackEngine(spec(duration_s=10.0))
    e.apply(0.0, 0.0)
    e.apply(0.5, 0.0)
    e.stop()
    assert e.state is AttackState.STOPPED
    assert e.t_end == 0.5
    assert e.apply(0.6, 4.0).alpha_hat_deg == 4.0
    assert e.samples_modified == 2


def test_deterministic() -> None:
    ts = times(100)
    alphas = operator_wave(ts)
    s = spec(profile="sine", period_s=1.3, trigger={"kind": "mid_turn"})
    assert run(s, ts, alphas) == run(s, ts, alphas)


# --- triggers --------------------------------------------------------------


def synthetic_turn(ts: list[float], t_turn: float = 2.0, peak: float = 180.0, sign: float = 1.0) -> list[float]:
    """Straight, then a smooth turn: |alpha| = peak * sin(pi * (t - t_turn) / 4) over 4 s."""
    out = []
    for t in ts:
        x = (t - t_turn) / 4.0
        out.append(sign * peak * math.sin(math.pi * x) if 0.0 <= x <= 1.0 else 0.0)
    return out


def first_active(act: list[bool]) -> int:
    return act.index(True)


def test_trigger_now_is_first_command() -> None:
    ts = times(30, t0=5.0)
    _out, act = run(spec(), ts, [0.0] * 30)
    assert first_active(act) == 0
    assert sum(act) == 20


def test_trigger_at_time_first_sample_at_or_after() -> None:
    ts = times(50)
    _out, act = run(spec(trigger={"kind": "at_time", "t_sim": 1.05}), ts, [0.0] * 50)
    assert first_active(act) == 11  # t = 1.1 is the first sample >= 1.05


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_trigger_turn_start_on_synthetic_turn(sign: float) -> None:
    ts = times(100)
    alphas = synthetic_turn(ts, sign=sign)
    _out, act = run(spec(trigger={"kind": "turn_start"}), ts, alphas)
    i = first_active(act)
    expected = next(k for k, a in enumerate(alphas) if abs(a) >= 60.0)
    assert i == expected
    assert abs(alphas[i - 1]) < 60.0 <= abs(alphas[i])


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_trigger_mid_turn_just_after_peak(sign: float) -> None:
    ts = times(100)
    alphas = synthetic_turn(ts, sign=sign)  # peak at t = 4.0 (k = 40)
    _out, act = run(spec(trigger={"kind": "mid_turn"}), ts, alphas)
    i = first_active(act)
    peak = max(abs(a) for a in alphas)
    expected = next(k for k in range(41, 100) if abs(alphas[k]) <= 0.95 * peak)
    assert i == expected
    assert 4.0 < ts[i] < 5.0  # approximately the middle of the 2..6 s turn


def test_turn_triggers_need_straight_first() -> None:
    # Armed in the middle of a turn: waits for the next turn.
    ts = times(200)
    turn = synthetic_turn(ts, t_turn=4.0)
    alphas = [150.0 if k < 10 else (5.0 if k < 40 else turn[k]) for k in range(200)]
    _out, act = run(spec(trigger={"kind": "turn_start"}), ts, alphas)
    assert first_active(act) > 40


def test_turn_trigger_gated_by_t_sim() -> None:
    ts = times(200)
    alphas = [a + b for a, b in zip(synthetic_turn(ts, t_turn=1.0), synthetic_turn(ts, t_turn=10.0), strict=True)]
    _out, act = run(spec(trigger={"kind": "turn_start", "t_sim": 6.0}), ts, alphas)
    assert ts[first_active(act)] > 10.0


def test_no_trigger_without_turn() -> None:
    ts = times(100)
    out, act = run(spec(trigger={"kind": "turn_start"}), ts, [10.0] * 100)
    assert not any(act)
    assert out == [10.0] * 100


# --- validation ------------------------------------------------------------


def locs(exc: ValidationError) -> list[tuple[Any, ...]]:
    return [tuple(e["loc"]) for e in exc.errors()]


@pytest.mark.parametrize(
    ("patch", "loc"),
    [
        ({"profile": "lasers"}, ("profile",)),
        ({"magnitude_deg": float("nan")}, ("magnitude_deg",)),
        ({"magnitude_deg": float("inf")}, ("magnitude_deg",)),
        ({"magnitude_deg": 2000.0}, ("magnitude_deg",)),
        ({"duration_s": -1.0}, ("duration_s",)),
        ({"duration_s": 0.0}, ("duration_s",)),
        ({"duration_s": 601.0}, ("duration_s",)),
        ({"trigger": {"kind": "at_time"}}, ("trigger", "t_sim")),
        ({"trigger": {"kind": "at_time", "t_sim": -1.0}}, ("trigger", "t_sim")),
        ({"trigger": {"kind": "at_time", "t_sim": float("nan")}}, ("trigger", "t_sim")),
        ({"trigger": {"kind": "whenever"}}, ("trigger", "kind")),
        ({"profile": "sine"}, ("period_s",)),
        ({"profile": "sine", "period_s": 0.0}, ("period_s",)),
        ({"profile": "custom"}, ("waveform",)),
        ({"profile": "custom", "waveform": [[0.0, 1.0], [0.0, 2.0]]}, ("waveform",)),
        ({"profile": "custom", "waveform": [[1.0, 1.0], [0.5, 2.0]]}, ("waveform",)),
        ({"profile": "custom", "waveform": [[0.0, 1.0]]}, ("waveform",)),
        ({"profile": "custom", "waveform": [[0.0, 1.0], [1.0, float("nan")]]}, ("waveform", 1, 1)),
        ({"profile": "custom", "waveform": [[i * 0.1, 0.0] for i in range(1001)]}, ("waveform",)),
        ({"vehicle_id": "../x"}, ("vehicle_id",)),
        ({"vehicle_id": "a/b"}, ("vehicle_id",)),
        ({"vehicle_id": "a" * 65}, ("vehicle_id",)),
        ({"vehicle_id": ""}, ("vehicle_id",)),
        ({"vehicle_id": "v1\n"}, ("vehicle_id",)),
        ({"vehicle_id": "tod/*"}, ("vehicle_id",)),
        ({"id": "x y"}, ("id",)),
        ({"unknown": 1}, ("unknown",)),
    ],
)
def test_validation_names_the_field(patch: dict[str, Any], loc: tuple[Any, ...]) -> None:
    body: dict[str, Any] = {
        "vehicle_id": "veh-1",
        "profile": "pulse",
        "magnitude_deg": 10.0,
        "duration_s": 2.0,
    }
    body.update(patch)
    with pytest.raises(ValidationError) as ei:
        AttackSpec.model_validate(body)
    assert loc in locs(ei.value)


def test_vehicle_id_of_64_chars_is_fine_and_defaults() -> None:
    s = AttackSpec.model_validate({"vehicle_id": "a" * 64, "profile": "freeze"})
    assert s.trigger.kind == "now" and s.duration_s == 2.0 and s.stealth is False and s.id is None
    assert s.with_id("atk-1").id == "atk-1"
    with pytest.raises(ValueError):
        s.with_id("../1")


def test_json_round_trip() -> None:
    s = spec(profile="custom", waveform=[(0.0, 1.0), (1.0, 2.0)], stealth=True, id="atk-7")
    assert AttackSpec.model_validate_json(s.model_dump_json()) == s


# --- direction: the sign of eps relative to the turn seen at the trigger -------------------------------------

OFFSETS: list[tuple[str, dict[str, Any], Any]] = [
    ("pulse", {}, lambda tau: 200.0),
    ("ramp", {}, lambda tau: 200.0 * tau / 2.0),
    ("bias", {}, lambda tau: 200.0 * (0.5 - 0.5 * math.cos(math.pi * tau / 0.5) if tau < 0.5 else 1.0)),
    ("sine", {"period_s": 1.6}, lambda tau: 200.0 * math.sin(2 * math.pi * tau / 1.6)),
    ("custom", {"waveform": [[0.0, 0.0], [1.0, 200.0], [2.0, 50.0]]},
     lambda tau: 200.0 * tau if tau <= 1.0 else 200.0 - 150.0 * (tau - 1.0)),
]


@pytest.mark.parametrize(("profile", "extra", "offset"), OFFSETS)
@pytest.mark.parametrize("turn", [1.0, -1.0])
@pytest.mark.parametrize(("direction", "factor"), [("absolute", None), ("with", 1.0), ("oppose", -1.0)])
def test_direction_flips_the_sign_per_turn(profile: str, extra: dict[str, Any], offset: Any, turn: float,
                                           direction: str, factor: float | None) -> None:
    ts = times(100)
    alphas = synthetic_turn(ts, peak=150.0, sign=turn)  # a left (+) or right (-) turn starting at t = 2 s
    mag = {} if profile == "custom" else {"magnitude_deg": 200.0}
    s = spec(profile=profile, trigger={"kind": "turn_start"}, direction=direction, **mag, **extra)
    out, act = run(s, ts, alphas)
    k0 = act.index(True)
    want_sign = 1.0 if factor is None else factor * turn  # absolute: as written, whatever the turn
    for k in range(len(ts)):
        if act[k]:
            tau = ts[k] - ts[k0]
            want = max(-540.0, min(540.0, alphas[k] + want_sign * offset(tau)))
            assert out[k] == pytest.approx(want, abs=1e-9), (k, tau)
        else:
            assert out[k] == alphas[k]
    deltas = [o - a for o, a, x in zip(out, alphas, act, strict=True) if x and abs(o - a) > 1e-6]
    assert deltas  # the attack did something, and every sample pushes the same way as the first (no sine here)
    if profile != "sine":
        assert all(math.copysign(1.0, d) == want_sign for d in deltas)


def test_direction_is_resolved_once_at_the_trigger() -> None:
    # the operator counter-steers through zero during the window: the sign chosen at the trigger holds
    e = AttackEngine(spec(direction="oppose", magnitude_deg=100.0, duration_s=2.0))
    assert e.sign == 1.0
    assert e.apply(0.0, -80.0).alpha_hat_deg == pytest.approx(20.0)  # right turn: oppose pushes left
    assert e.sign == 1.0
    assert e.apply(0.5, 30.0).alpha_hat_deg == pytest.approx(130.0)
    e = AttackEngine(spec(direction="oppose", magnitude_deg=100.0, duration_s=2.0))
    e.apply(0.0, 80.0)
    assert e.sign == -1.0 and e.apply(0.5, -30.0).alpha_hat_deg == pytest.approx(-130.0)


@pytest.mark.parametrize("direction", ["with", "oppose"])
def test_direction_when_straight_applies_as_written(direction: str) -> None:
    e = AttackEngine(spec(direction=direction, magnitude_deg=100.0))
    assert e.apply(0.0, 0.5).alpha_hat_deg == pytest.approx(100.5)
    assert e.sign == 1.0


def test_maneuver_swap_oppose_is_its_own_behaviour() -> None:
    for alpha in (80.0, -80.0, 0.0):
        outs = []
        for direction in ("absolute", "oppose"):
            e = AttackEngine(spec(profile="maneuver_swap", magnitude_deg=200.0, duration_s=3.0, direction=direction))
            e.apply(0.0, alpha)
            outs.append(e.apply(1.5, alpha).alpha_hat_deg)
        assert outs[0] == outs[1]


@pytest.mark.parametrize(
    "patch",
    [
        {"direction": "against"},
        {"direction": "oppose", "magnitude_deg": -200.0},
        {"direction": "with", "magnitude_deg": -1.0},
        {"direction": "with", "profile": "maneuver_swap"},
        {"direction": "oppose", "profile": "freeze"},
        {"direction": "with", "profile": "freeze"},
    ],
)
def test_direction_validation_names_the_field(patch: dict[str, Any]) -> None:
    body: dict[str, Any] = {"vehicle_id": "veh-1", "profile": "pulse", "magnitude_deg": 10.0}
    body.update(patch)
    with pytest.raises(ValidationError) as ei:
        AttackSpec.model_validate(body)
    assert ("direction",) in locs(ei.value)


def test_direction_defaults_to_absolute_and_round_trips() -> None:
    assert spec().direction == "absolute"
    s = spec(direction="oppose", trigger={"kind": "mid_turn"})
    assert AttackSpec.model_validate_json(s.model_dump_json()) == s
    assert spec(profile="maneuver_swap", direction="oppose").direction == "oppose"
