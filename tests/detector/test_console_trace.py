"""Issue 10, core side of the console: the mission as received and the physics alerts' trace.

``DetectorCore.mission`` serves the mission GeoJSON the detector received (parsed once, bounded, rebuilt
from the reference when the text was not kept); ``physics.residual`` and ``physics.turn_signature``
alerts carry ``evidence["trace"]``: the last ~20 s of the signals that explain them, bounded and rounded,
from a per-vehicle ring freed with the vehicle.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest

from tod_detector import core as core_mod
from tod_detector import events
from tod_detector.core import TRACE_SAMPLES, TRACE_SERIES, CoreConfig, DetectorCore, TraceRing
from tod_detector.fuzz import Drive
from tod_detector.model import AlertKind, AlertStatus, NewAlert
from tod_detector.physics_stage import TurnSignatureStage
from tod_detector.reference import parse_reference
from tod_detector.residual import ResidualCalibration

ROOT = Path(__file__).resolve().parents[2]
MISSIONS = sorted((ROOT / "services/operator-sim/src/tod_operator_sim/missions").glob("*.geojson"))
MISSION_TEXT = MISSIONS[0].read_text(encoding="utf-8")
CAL = ResidualCalibration.load()


def _core(**kw: object) -> DetectorCore:
    return DetectorCore(CoreConfig(idle_ttl_s=math.inf, stale_after_s=math.inf), **kw)  # type: ignore[arg-type]


def _attacked(core: DetectorCore, *, steps: int = 300, fdi: tuple[int, int] = (30, 160),
              stealth: bool = False) -> Iterator[list[NewAlert]]:
    """Mission 0001 driven at 10 Hz with a 200 deg steering FDI over samples ``fdi``."""
    ref = parse_reference(MISSION_TEXT)
    yield core.on_reference("v0", ref, 0.0, geojson=MISSION_TEXT)
    d = Drive("v0", ref, config="ev4", speed_mps=8.0, stealth=stealth)
    for k in range(steps):
        d.fdi_deg = 200.0 if fdi[0] <= k < fdi[1] else 0.0
        cmd, tlm = d.step()
        yield core.on_command("v0", events.command(cmd), 0.0, authenticated=True)
        yield core.on_telemetry("v0", events.telemetry(tlm), 0.0, authenticated=True)


def _residual_alerts(**kw: object) -> list[NewAlert]:
    core = _core(residual=CAL)
    return [a for batch in _attacked(core, **kw) for a in batch  # type: ignore[arg-type]
            if a.kind is AlertKind.PHYSICS_RESIDUAL]


def _check_shape(trace: dict[str, object]) -> None:
    t = trace["t_sim"]
    series = trace["series"]
    assert isinstance(t, list) and isinstance(series, dict)
    assert 0 < len(t) <= TRACE_SAMPLES <= 300
    assert t == sorted(t) and len(set(t)) == len(t)
    assert set(series) <= set(TRACE_SERIES)
    for name, values in series.items():
        assert len(values) == len(t), name
    json.dumps(trace, allow_nan=False)  # no NaN/inf: strict JSON


def test_the_first_residual_alert_carries_the_trace_up_to_the_alarm() -> None:
    alerts = _residual_alerts()
    first = alerts[0]
    assert first.status is AlertStatus.FIRING
    trace = first.evidence["trace"]
    _check_shape(trace)
    assert set(trace["series"]) == set(TRACE_SERIES)  # the residual runs: every signal is there
    assert trace["t_sim"][-1] == pytest.approx(first.starts_at_sim)  # ends at the alarm sample
    assert trace["series"]["cusum_over_h"][-1] >= 1.0  # the CUSUM crossed its threshold there
    assert trace["threshold"]["cusum_over_h"] == 1.0
    assert trace["threshold"]["residual_score"] == pytest.approx(round(CAL.cusum_k, 3))
    assert trace["marks"] == {"start": pytest.approx(first.starts_at_sim)}
    sent, echo = trace["series"]["steering_sent_deg"], trace["series"]["steering_echo_deg"]
    attacked = [e - s for s, e in zip(sent, echo, strict=True) if s is not None and e is not None and abs(e - s) > 1]
    assert attacked and all(d == pytest.approx(200.0, abs=0.2) for d in attacked)  # the FDI, as executed
    meas, pred = trace["series"]["yaw_rate_meas_degps"], trace["series"]["yaw_rate_pred_degps"]
    assert any(p is not None for p in pred)
    assert all(m is None or round(m, 2) == m for m in meas)  # rounded


def test_the_closing_update_has_the_trace_of_the_whole_episode_within_20_s() -> None:
    alerts = _residual_alerts(steps=420)
    closed = [a for a in alerts if a.status is AlertStatus.RESOLVED]
    assert closed, [a.status for a in alerts]
    trace = closed[0].evidence["trace"]
    _check_shape(trace)
    assert trace["t_sim"][-1] - trace["t_sim"][0] <= (TRACE_SAMPLES - 1) * 0.1 + 1e-6  # at most the last 20 s
    assert trace["t_sim"][-1] == pytest.approx(closed[0].ends_at_sim + core_mod.RESIDUAL_QUIET_S, abs=0.15)
    assert set(trace["marks"]) == {"start", "last_alarm"}
    # the whole episode, with the seconds before it: from before the start to after the last alarm
    assert trace["t_sim"][0] <= trace["marks"]["start"] - 1.0
    assert trace["marks"]["start"] < trace["marks"]["last_alarm"] < trace["t_sim"][-1]


def test_stealth_attack_shows_only_in_the_yaw_rate_not_in_the_steering() -> None:
    alerts = _residual_alerts(stealth=True)
    trace = alerts[0].evidence["trace"]
    sent, echo = trace["series"]["steering_sent_deg"], trace["series"]["steering_echo_deg"]
    assert all(s == e for s, e in zip(sent, echo, strict=True) if s is not None)  # the echo lies
    meas, pred = trace["series"]["yaw_rate_meas_degps"], trace["series"]["yaw_rate_pred_degps"]
    gap = max(abs(m - p) for m, p in zip(meas, pred, strict=True) if m is not None and p is not None)
    assert gap > 10.0  # deg/s: physics reveals it


class AlwaysLeft:
    """A stand-in turn classifier (the stage's Classifier protocol): every window looks like a left turn
    (anomalous at the mission's right turns)."""

    def __init__(self) -> None:
        self.classes = ["lt", "rt", "ut"]
        self.window = 40

    def log_proba(self, windows: npt.ArrayLike) -> npt.NDArray[np.float32]:
        n = np.asarray(windows).shape[0]
        return np.tile(np.array([[-0.01, -5.0, -5.0]], dtype=np.float32), (n, 1))


def test_turn_signature_alerts_carry_the_trace_with_the_turn_marked() -> None:
    core = _core(turn_stage=TurnSignatureStage({"D": AlwaysLeft()}))
    out: list[NewAlert] = []
    for batch in _attacked(core, steps=500, fdi=(0, 0)):
        out += batch
        out += core.flush_physics()
    turns = [a for a in out if a.kind is AlertKind.PHYSICS_TURN_SIGNATURE]
    assert turns
    trace = turns[0].evidence["trace"]
    _check_shape(trace)
    # the residual is off: its signals are left out, the measured ones are there
    assert set(trace["series"]) == {"yaw_rate_meas_degps", "steering_echo_deg", "speed_mps"}
    assert "threshold" not in trace
    assert trace["t_sim"][0] <= trace["marks"]["turn"] <= trace["marks"]["decided"] <= trace["t_sim"][-1] + 0.05


def test_no_ring_without_a_physics_stage_and_the_ring_is_freed_with_the_vehicle() -> None:
    plain = _core()
    for _ in _attacked(plain, steps=20):
        pass
    assert plain.tracks["v0"].trace is None
    core = DetectorCore(CoreConfig(idle_ttl_s=10.0, stale_after_s=1.0), residual=CAL)
    for _ in _attacked(core, steps=400):
        pass
    tr = core.tracks["v0"]
    assert tr.trace is not None and len(tr.trace) == TRACE_SAMPLES
    assert tr.trace.nbytes == TRACE_SAMPLES * (1 + len(TRACE_SERIES)) * 8  # fixed, whatever was driven
    assert core.mission_chars_kept == len(MISSION_TEXT)
    _, evicted = core.sweep(100.0)
    assert evicted == ["v0"] and "v0" not in core.tracks
    assert tr.trace is None and tr.mission_text is None and tr.mission_doc is None
    assert core.mission_chars_kept == 0


def test_non_finite_signals_are_null_in_the_trace() -> None:
    ring = TraceRing(5)
    ring.add((1.0, math.nan, math.inf, 1.23456, -math.inf, 2.0, 3.0, 4.0))
    ring.add((math.nan, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0))  # no time: the row is left out
    ring.add((1.1, 0.5, 0.25, 1.0, 2.0, 3.0, 4.0, 5.0))
    snap = ring.snapshot({"cusum_over_h": 1.0, "residual_score": math.nan}, {"start": 1.0, "bad": math.nan})
    assert snap["t_sim"] == [1.0, 1.1]
    assert snap["series"]["residual_score"] == [None, 0.5]
    assert snap["series"]["cusum_over_h"] == [None, 0.25]
    assert snap["series"]["yaw_rate_meas_degps"] == [1.23, 1.0]
    assert snap["threshold"] == {"cusum_over_h": 1.0}
    assert snap["marks"] == {"start": 1.0}
    for k in range(12):  # wraps: oldest first, at most the ring's size
        ring.add((2.0 + k, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0))
    assert ring.snapshot()["t_sim"] == [9.0, 10.0, 11.0, 12.0, 13.0]
    json.dumps(snap, allow_nan=False)


# -- the mission as received ------------------------------------------------------------------------------


def test_mission_is_served_as_received_and_parsed_once() -> None:
    core = _core()
    assert core.mission("v0") is None
    core.on_mission("v0", MISSION_TEXT, 0.0)
    doc = core.mission("v0")
    assert doc == json.loads(MISSION_TEXT)
    assert doc is not None and doc["features"][0]["properties"]["grid"]  # what the reference does not keep
    assert core.mission("v0") is doc  # parsed once
    assert core.mission("nobody") is None


def test_a_new_mission_replaces_the_old_one_and_its_budget() -> None:
    core = _core()
    core.on_reference("v0", parse_reference(MISSION_TEXT), 0.0, geojson=MISSION_TEXT)
    other = MISSIONS[1].read_text(encoding="utf-8")
    core.on_reference("v0", parse_reference(other), 0.0, geojson=other)
    assert core.mission("v0") == json.loads(other)
    assert core.mission_chars_kept == len(other)


def test_without_the_text_or_over_the_bound_the_mission_is_rebuilt_from_the_reference(
        monkeypatch: pytest.MonkeyPatch) -> None:
    core = _core()
    ref = parse_reference(MISSION_TEXT)
    core.on_reference("v0", ref, 0.0)  # the caller did not hand the text in
    doc = core.mission("v0")
    assert doc is not None and doc["properties"]["rebuilt"] is True
    again = parse_reference(json.dumps(doc))  # a valid mission: same route and intersections
    assert again.mission_id == ref.mission_id
    assert np.allclose(again.route_xy, ref.route_xy, atol=0.01)
    assert [(i.id, i.maneuver, i.eta_s, i.window_s) for i in again.intersections] == [
        (i.id, i.maneuver, i.eta_s, i.window_s) for i in ref.intersections]
    monkeypatch.setattr(core_mod, "MAX_MISSIONS_KEPT_CHARS", len(MISSION_TEXT) + 10)
    core.on_reference("v1", ref, 0.0, geojson=MISSION_TEXT)
    core.on_reference("v2", ref, 0.0, geojson=MISSION_TEXT)  # over the total budget: not kept
    assert core.mission_chars_kept == len(MISSION_TEXT)
    d1, d2 = core.mission("v1"), core.mission("v2")
    assert d1 is not None and "rebuilt" not in d1["properties"]
    assert d2 is not None and d2["properties"]["rebuilt"] is True
