"""Property tests of the detection core (issue 11): no decodable message, in any order, raises inside it.

Streams for a few vehicles are built from the shipped missions (and mutated
ones), vehicles driving them (``tod_detector.fuzz.Drive``: commands, telemetry
with echo, FDI), telemetry with arbitrary values inside the codec's ranges,
context events, sweeps and physics flushes, in an order hypothesis chooses.
Every message goes through ``codec.decode`` first (only decodable ones reach
the core), the core runs with the shipped residual calibration and ONNX turn
models, and ``on_error`` must never be called. A second group injects a failing
check and shows the other checks' alerts are still returned.
"""

from __future__ import annotations

import contextlib
import json
import math
from collections.abc import Callable, Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import pytest
from google.protobuf.message import Message
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tod_common.seq import SeqTracker
from tod_detector import events
from tod_detector.core import CoreConfig, DetectorCore, TooManyVehicles
from tod_detector.fuzz import EVENT_OF, STREAMS, Drive
from tod_detector.integrity import CommandIntegrity
from tod_detector.model import AlertKind, AlertStatus, NewAlert
from tod_detector.physics_stage import TurnSignatureStage, shipped_stage
from tod_detector.reference import parse_reference
from tod_detector.residual import ResidualCalibration, ResidualDetector
from tod_detector.route_monitor import RouteMonitor
from tod_proto import codec, tod_pb2

ROOT = Path(__file__).resolve().parents[2]
MISSIONS = [p.read_text(encoding="utf-8")
            for p in sorted((ROOT / "services/operator-sim/src/tod_operator_sim/missions").glob("*.geojson"))]
CAL = ResidualCalibration.load()
STAGE = shipped_stage()
#: The shell's hand-over to the core per decoded message type: the fuzzer's (tod_detector.events; a mission's text).
HAND_OVER: dict[type[Message], Callable[[Any], Any]] = {cls: EVENT_OF[stream] for stream, cls in STREAMS.items()}
VIDS = ("v0", "v1", "v2")
SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                            HealthCheck.data_too_large])


def new_core(errors: list[tuple[str, BaseException]], max_vehicles: int = 8) -> DetectorCore:
    stage = TurnSignatureStage(STAGE.classifiers) if STAGE is not None else None
    return DetectorCore(CoreConfig(max_vehicles=max_vehicles, idle_ttl_s=20.0, stale_after_s=1.0), turn_stage=stage,
                        residual=CAL, on_error=lambda where, exc: errors.append((where, exc)))


def check_alert(a: NewAlert) -> None:
    """What every alert must be: possible times, no end while firing."""
    assert isinstance(a, NewAlert)
    assert datetime(1970, 1, 1, tzinfo=UTC) <= a.starts_at <= datetime(2200, 1, 1, tzinfo=UTC)
    assert math.isfinite(a.starts_at_sim)
    if a.status is AlertStatus.FIRING:
        assert a.ends_at is None and a.ends_at_sim is None, a
    if a.ends_at_sim is not None:
        assert a.ends_at_sim >= a.starts_at_sim and a.ends_at is not None and a.ends_at >= a.starts_at
    json.dumps(a.evidence)  # serialisable as the store and the wire need it


# -- strategies -------------------------------------------------------------------------------------
def _in_range(lo: float, hi: float, integer: bool) -> st.SearchStrategy[Any]:
    if integer:
        return st.one_of(st.sampled_from([int(lo), int(hi), 0, 1]), st.integers(int(lo), int(hi)))
    return st.one_of(st.sampled_from([lo, hi, 0.0, -0.0, 5e-324]), st.floats(lo, hi), st.floats(-1.0, 1.0))


def _fill(data: st.DataObject, msg: Message) -> None:
    """Random values inside the codec's ranges for some of the numeric fields of ``msg``."""
    for name, (lo, hi) in codec.RANGES.get(msg.DESCRIPTOR.name, {}).items():
        if not data.draw(st.booleans()):
            continue
        f = msg.DESCRIPTOR.fields_by_name[name]
        integer = f.type not in (f.TYPE_DOUBLE, f.TYPE_FLOAT)
        if f.is_repeated:
            getattr(msg, name)[:] = data.draw(st.lists(_in_range(lo, hi, integer), max_size=8))
        else:
            setattr(msg, name, data.draw(_in_range(lo, hi, integer)))


def _json_values() -> st.SearchStrategy[Any]:
    leaves = st.one_of(st.none(), st.booleans(), st.integers(-(10**30), 10**30), st.floats(allow_nan=False),
                       st.text(max_size=30))
    return st.recursive(leaves, lambda c: st.one_of(st.lists(c, max_size=4), st.dictionaries(st.text(max_size=8), c,
                                                                                                max_size=4)),
                        max_leaves=12)


@st.composite
def mission_texts(draw: st.DrawFn, base: str | None = None) -> str:
    """A shipped mission (``base`` or any), as is or mutated: another expected maneuver or time window (valid),
    or hostile values, keys, geometry, text."""
    text = base if base is not None else draw(st.sampled_from(MISSIONS))
    how = draw(st.sampled_from(["as_is", "maneuver", "eta", "value", "delete", "truncate", "id", "geometry",
                                "nest"]))
    if how == "as_is":
        return text
    if how == "truncate":
        return text[: draw(st.integers(0, len(text)))]
    if how == "nest":
        depth = draw(st.sampled_from([33, 500, 3000]))
        return '{"type": "FeatureCollection", "features": ' + "[" * depth + "]" * depth + "}"
    doc = json.loads(text)
    feats = doc["features"]
    f = feats[draw(st.integers(0, len(feats) - 1))]
    if how in ("maneuver", "eta"):
        for g in feats[1:]:
            if how == "maneuver" and draw(st.integers(0, 2)) == 0:
                g["properties"]["maneuver"] = draw(st.sampled_from(["st", "lt", "rt", "ut"]))
            elif how == "eta":
                g["properties"]["eta_s"] = round(g["properties"]["eta_s"] * draw(st.sampled_from([0.2, 3.0])), 1)
                g["properties"]["window_s"] = draw(st.sampled_from([0.0, 1.0, 1e9]))
    elif how == "value":
        key = draw(st.sampled_from([*sorted(f["properties"]), "origin", "route_index", "eta_s"]))
        f["properties"][key] = draw(_json_values())
    elif how == "delete":
        f.pop(draw(st.sampled_from(["geometry", "properties", "type"])), None)
    elif how == "id":
        feats[0]["properties"]["mission_id"] = draw(st.text(max_size=200))
    else:
        g = f.get("geometry") or {}
        coords = g.get("coordinates")
        if isinstance(coords, list) and coords and isinstance(coords[0], list):
            coords[draw(st.integers(0, len(coords) - 1))] = draw(st.lists(_json_values(), max_size=3))
        else:
            f["geometry"] = draw(_json_values())
    return json.dumps(doc, allow_nan=True)


OPS = ("drive", "drive", "drive", "telemetry", "command", "mission", "context", "auth", "sweep", "flush")


@st.composite
def scenarios(draw: st.DrawFn) -> list[tuple[str, int, Any]]:
    """A list of (op, vehicle index, argument)."""
    ops = []
    for _ in range(draw(st.integers(1, 25))):
        op = draw(st.sampled_from(OPS))
        arg: Any = None
        if op == "drive":
            arg = draw(st.integers(1, 150))
        elif op == "sweep":
            arg = draw(st.sampled_from([0.1, 0.5, 1.5, 30.0]))
        ops.append((op, draw(st.integers(0, len(VIDS) - 1)), arg))
    return ops


class Driver:
    """Feeds a scenario to a core, every message through ``codec.decode`` first."""

    def __init__(self, core: DetectorCore, data: st.DataObject) -> None:
        self.core = core
        self.data = data
        self.now = 0.0
        self.alerts: list[NewAlert] = []
        refs = [parse_reference(m) for m in MISSIONS]
        self.drives = {vid: Drive(vid, refs[i % len(refs)], config=("ev1", "ev2", "ev4")[i % 3])
                       for i, vid in enumerate(VIDS)}

    def _deliver(self, fn: Callable[..., list[NewAlert]], vid: str, msg: Message, **trust: Any) -> None:
        try:
            decoded = codec.decode(type(msg), msg.SerializeToString(), key_vehicle=vid)
        except codec.BadMessage:
            return  # not decodable: never reaches the core
        try:  # what the shell hands over: the decoded message's event (a mission: its text)
            got = fn(vid, HAND_OVER[type(decoded)](decoded), self.now, **trust)
        except TooManyVehicles:
            return
        except ValueError:
            assert fn == self.core.on_mission, "only a mission may be refused with ValueError"
            return
        self.alerts += got

    def run(self, ops: list[tuple[str, int, Any]]) -> None:
        core, data = self.core, self.data
        for op, i, arg in ops:
            vid = VIDS[i]
            d = self.drives[vid]
            self.now += 0.05
            if op == "drive":
                if data.draw(st.booleans()):
                    d.fdi_deg, d.stealth = data.draw(st.sampled_from([0.0, 25.0, -90.0])), data.draw(st.booleans())
                for _ in range(arg):
                    cmd, tlm = d.step()
                    self._deliver(core.on_command, vid, cmd)
                    self._deliver(core.on_telemetry, vid, tlm)
                    self.now += 0.1
            elif op == "telemetry":
                t = tod_pb2.Telemetry(header=codec.header(vid, 0, 0.0, 0))
                _fill(data, t)
                _fill(data, t.header)
                if data.draw(st.booleans()):
                    _fill(data, t.echo)
                for _ in range(data.draw(st.integers(0, 8))):
                    _fill(data, t.motors.add())
                t.faults[:] = data.draw(st.lists(st.text(max_size=256), max_size=3))
                t.config = data.draw(st.sampled_from([0, 1, 2, 4, 7]))  # type: ignore[assignment]
                t.health = data.draw(st.sampled_from([0, 1, 2, 3, 9]))  # type: ignore[assignment]
                self._deliver(core.on_telemetry, vid, t, authenticated=data.draw(st.booleans()))
            elif op == "auth":  # a message the shell rejected: any stream and reason text
                with contextlib.suppress(TooManyVehicles):
                    self.alerts += core.on_auth_failure(vid, data.draw(st.text(max_size=80)),
                                                        data.draw(st.text(max_size=80)), self.now)
            elif op == "command":
                c = tod_pb2.ControlCommand(header=codec.header(vid, 0, 0.0, 0))
                _fill(data, c)
                _fill(data, c.header)
                self._deliver(core.on_command, vid, c)
            elif op == "mission":  # the one it drives, or any (mutated) one
                own = MISSIONS[i % len(MISSIONS)]
                text = data.draw(mission_texts(own) if data.draw(st.booleans()) else mission_texts())
                self._deliver(core.on_mission, vid, tod_pb2.Mission(header=codec.header(vid, 0, d.t), geojson=text))
            elif op == "context":
                ev = tod_pb2.ContextEvent(header=codec.header(vid, 0, d.t), event_id=data.draw(st.text(max_size=40)),
                                          intersection_id=data.draw(st.sampled_from(["", "I01", "I03"])),
                                          active=data.draw(st.booleans()))
                ev.kind = data.draw(st.sampled_from([0, 1, 2, 3, 4, 11]))  # type: ignore[assignment]
                _fill(data, ev)
                self._deliver(core.on_context, vid, ev, publisher_role=data.draw(
                    st.sampled_from([None, "operator", "infrastructure", "vehicle", ""])))
            elif op == "sweep":
                self.now += arg
                alerts, _ = core.sweep(self.now)
                self.alerts += alerts
            else:
                self.alerts += core.flush_physics()


@SETTINGS
@given(ops=scenarios(), data=st.data(), max_vehicles=st.sampled_from([2, 8]))
def test_any_sequence_of_decodable_messages_never_raises_and_reports_no_error(
        ops: list[tuple[str, int, Any]], data: st.DataObject, max_vehicles: int) -> None:
    errors: list[tuple[str, BaseException]] = []
    core = new_core(errors, max_vehicles)
    d = Driver(core, data)
    d.run(ops)
    d.alerts += core.flush_physics()
    d.alerts += core.sweep(d.now + 100.0)[0]
    assert errors == []
    for a in d.alerts:
        check_alert(a)
    assert len(core.tracks) <= max_vehicles


# -- an injected failing check: the others' alerts are kept ------------------------------------------
def _variant(text: str, intersection: int | None = None, maneuver: str = "", vertex: int | None = None) -> str:
    doc = json.loads(text)
    if intersection is not None:
        doc["features"][intersection]["properties"]["maneuver"] = maneuver
    if vertex is not None:
        doc["features"][0]["geometry"]["coordinates"][vertex][1] += 0.0005  # ~55 m north
    return json.dumps(doc)


def _scenario(core: DetectorCore) -> Iterator[list[NewAlert]]:
    """Mission 0001 with an FDI (mismatch, residual), a right turn where the route expects a left, a leg off
    the route and a gap in the stream."""
    yield core.on_reference("v0", parse_reference(_variant(MISSIONS[0], intersection=1, maneuver="lt")), 0.0)
    d = Drive("v0", parse_reference(_variant(MISSIONS[0], vertex=2)), config="ev4", speed_mps=8.0)
    for k in range(420):
        d.fdi_deg = 200.0 if 30 <= k < 160 else 0.0
        if k == 300:
            d.tlm_seq += 7
        cmd, tlm = d.step()
        yield core.on_command("v0", events.command(cmd), 0.0)
        yield core.on_telemetry("v0", events.telemetry(tlm), 0.0)
        if k % 5 == 0:
            yield core.flush_physics()


def _kinds(alerts: list[NewAlert]) -> set[tuple[str, str]]:
    return {(str(a.kind), a.fingerprint) for a in alerts}


BASELINE_ERRORS: list[tuple[str, BaseException]] = []
BASELINE = [a for batch in _scenario(new_core(BASELINE_ERRORS)) for a in batch]


def test_the_scenario_raises_alerts_of_every_check() -> None:
    assert BASELINE_ERRORS == []
    kinds = {a.kind for a in BASELINE}
    assert {AlertKind.INTEGRITY_COMMAND_MISMATCH, AlertKind.PHYSICS_RESIDUAL, AlertKind.ROUTE_WRONG_MANEUVER,
            AlertKind.ROUTE_OFF_ROUTE, AlertKind.INTEGRITY_STREAM_GAP} <= kinds, kinds


#: (where, what to break, the alert kinds that check (or what depends on it) produces)
BREAKS: list[tuple[str, tuple[type, str], set[AlertKind]]] = [
    ("check.residual", (ResidualDetector, "on_telemetry"), {AlertKind.PHYSICS_RESIDUAL}),
    ("check.integrity", (CommandIntegrity, "on_echo"), {AlertKind.INTEGRITY_COMMAND_MISMATCH}),
    ("check.route", (RouteMonitor, "update"),
     {AlertKind.ROUTE_WRONG_MANEUVER, AlertKind.ROUTE_OFF_ROUTE, AlertKind.ROUTE_TIME_WINDOW,
      AlertKind.PHYSICS_TURN_SIGNATURE}),
    ("check.turn_signature", (TurnSignatureStage, "on_telemetry"), {AlertKind.PHYSICS_TURN_SIGNATURE}),
    ("seq", (SeqTracker, "observe"), {AlertKind.INTEGRITY_STREAM_GAP}),
]


@pytest.mark.interpreted  # replaces a check's method on its class
@pytest.mark.parametrize(("where", "target", "owned"), BREAKS, ids=[b[0] for b in BREAKS])
def test_a_failing_check_keeps_every_other_checks_alerts(where: str, target: tuple[type, str], owned: set[AlertKind],
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    boom = RuntimeError(f"{where} is broken")

    def fail(*_: object, **__: object) -> None:
        raise boom

    monkeypatch.setattr(*target, fail)
    errors: list[tuple[str, BaseException]] = []
    got = [a for batch in _scenario(new_core(errors)) for a in batch]
    expected = [a for a in BASELINE if a.kind not in owned]
    assert expected and _kinds(got) == _kinds(expected)
    assert not {a.kind for a in got} & owned
    assert errors and {w for w, _ in errors} == {where} and all(e is boom for _, e in errors)


@pytest.mark.interpreted  # replaces ResidualDetector.on_telemetry
def test_command_mismatch_is_kept_when_the_residual_raises_on_the_same_sample(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Issue 11: an exception in the residual aborted on_telemetry and dropped the mismatch alert built before."""
    errors: list[tuple[str, BaseException]] = []
    core = new_core(errors)
    core.on_command("v0", events.command(tod_pb2.ControlCommand(header=codec.header("v0", 1, 0.1),
                                                                steering_wheel_deg=5.0)), 0.0)
    monkeypatch.setattr(ResidualDetector, "on_telemetry", lambda *a, **k: 1 / 0)
    t = tod_pb2.Telemetry(header=codec.header("v0", 1, 0.2), config=tod_pb2.DRIVETRAIN_CONFIG_EV1,
                          echo=tod_pb2.CommandEcho(seq=1, steering_wheel_deg=95.0))
    (a,) = core.on_telemetry("v0", events.telemetry(t), 0.0)
    assert a.kind is AlertKind.INTEGRITY_COMMAND_MISMATCH and a.status is AlertStatus.FIRING
    assert [(w, type(e)) for w, e in errors] == [("check.residual", ZeroDivisionError)]


def test_a_yaw_rate_of_1e200_straight_into_the_core_raises_nothing() -> None:
    """Issue 11: ``** 2`` overflowed for ~9 s of the vehicle's messages; the route check never ran."""
    errors: list[tuple[str, BaseException]] = []
    core = new_core(errors)
    got = []
    for k, batch in enumerate(_scenario(core)):
        got += batch
        if k == 200:  # a sample that bypasses the codec (which rejects it) with absurd physics
            t = tod_pb2.Telemetry(header=codec.header("v0", 10_000, 40.0), config=tod_pb2.DRIVETRAIN_CONFIG_EV4,
                                  yaw_rate_radps=1e200, ay_mps2=-1e308, velocity_mps=1e300,
                                  wheel_speed_radps=[1e308, -1e308, 0.0, 0.0])
            got += core.on_telemetry("v0", events.telemetry(t), 0.0)
    assert errors == []
    route = {AlertKind.ROUTE_WRONG_MANEUVER, AlertKind.ROUTE_OFF_ROUTE}
    assert {a.fingerprint for a in got if a.kind in route} == {a.fingerprint for a in BASELINE if a.kind in route}
    for a in got:
        check_alert(a)


def test_t_wall_ns_int64_max_straight_into_the_core_gives_possible_times() -> None:
    """Issue 11: the alert insert overflowed SQLite's integer and the sweep took the process down."""
    errors: list[tuple[str, BaseException]] = []
    core = new_core(errors)
    core.on_reference("v0", parse_reference(MISSIONS[0]), 0.0)
    got: list[NewAlert] = []
    for seq in range(12):
        t = tod_pb2.Telemetry(header=codec.header("v0", seq * 3, seq / 10, 2**63 - 1),
                              config=tod_pb2.DRIVETRAIN_CONFIG_EV4, latitude_deg=48.1, longitude_deg=11.5)
        got += core.on_telemetry("v0", events.telemetry(t), 0.0)
    got += core.sweep(5.0)[0]
    assert {AlertKind.INTEGRITY_STREAM_GAP, AlertKind.ROUTE_OFF_ROUTE} <= {a.kind for a in got} and errors == []
    assert any("stale_after_s" in a.evidence for a in got)  # the sweep's stale alert too
    for a in got:
        check_alert(a)
        assert a.starts_at == datetime(2200, 1, 1, tzinfo=UTC)
