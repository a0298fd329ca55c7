"""The wire contract: round trips, validation of bad payloads, and fresh generated bindings."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from tod_proto import SCHEMA_VERSION, codec, keys, tod_pb2

ROOT = Path(__file__).resolve().parents[2]


def _cmd(**kw: float) -> tod_pb2.ControlCommand:
    return tod_pb2.ControlCommand(header=codec.header("van-1", 7, 1.5), **kw)


def test_generated_bindings_are_fresh() -> None:
    r = subprocess.run([sys.executable, str(ROOT / "proto" / "generate.py"), "--check"],
                       capture_output=True, text=True, check=False)
    assert r.returncode == 0, r.stdout + r.stderr


@pytest.mark.parametrize(
    "msg",
    [
        _cmd(steering_wheel_deg=-123.5, accelerator_pct=12.0, brake_pct=0.0),
        tod_pb2.Telemetry(header=codec.header("van-1", 1, 0.1), config=tod_pb2.DRIVETRAIN_CONFIG_EV4,
                          battery_soc=0.8, latitude_deg=48.1, longitude_deg=11.5, wheel_speed_radps=[1, 2, 3, 4],
                          motors=[tod_pb2.Motor(position=tod_pb2.MOTOR_POSITION_FRONT_LEFT, torque_nm=12.0)],
                          echo=tod_pb2.CommandEcho(seq=6, steering_wheel_deg=10.0)),
        tod_pb2.Mission(header=codec.header("van-1", 0, 0.0), mission_id="m-1", geojson='{"type":"FeatureCollection"}'),
        tod_pb2.ContextEvent(header=codec.header("van-1", 0, 3.0), event_id="c1",
                             kind=tod_pb2.CONTEXT_KIND_ROAD_CLOSURE, radius_m=50.0,
                             closed_edges=[tod_pb2.GridEdge(from_node="1_2", to_node="1_3")]),
        tod_pb2.Alert(header=codec.header("van-1", 0, 3.0), id="a1", kind="route.wrong_maneuver",
                      status=tod_pb2.ALERT_STATUS_FIRING, evidence_json="{}"),
    ],
)
def test_round_trip(msg: object) -> None:
    data = msg.SerializeToString()  # type: ignore[attr-defined]
    back = codec.decode(type(msg), data, key_vehicle="van-1")  # type: ignore[arg-type]
    assert back == msg
    assert back.header.schema_version == SCHEMA_VERSION


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"\xff\xff\xff\xff", "malformed"),
        (b"\x00" * (codec.MAX_PAYLOAD_BYTES + 1), "oversized"),
        (_cmd(steering_wheel_deg=float("nan")).SerializeToString(), "non_finite"),
        (_cmd(accelerator_pct=float("inf")).SerializeToString(), "non_finite"),
        (_cmd(brake_pct=150.0).SerializeToString(), "out_of_range"),
        (_cmd(steering_wheel_deg=5000.0).SerializeToString(), "out_of_range"),
        (tod_pb2.ControlCommand(header=tod_pb2.Header(schema_version=2, vehicle_id="van-1")).SerializeToString(),
         "schema_version"),
        (tod_pb2.ControlCommand(header=codec.header("../etc", 1, 0.0)).SerializeToString(), "bad_vehicle_id"),
        (tod_pb2.ControlCommand(header=codec.header("van-2", 1, 0.0)).SerializeToString(), "key_mismatch"),
    ],
)
def test_bad_payloads_are_rejected_with_a_reason(payload: bytes, reason: str) -> None:
    with pytest.raises(codec.BadMessage) as err:
        codec.decode(tod_pb2.ControlCommand, payload, key_vehicle="van-1")
    assert err.value.reason == reason
    assert reason in codec.REASONS


def test_nested_non_finite_is_found() -> None:
    t = tod_pb2.Telemetry(header=codec.header("van-1", 1, 0.1), battery_soc=0.5,
                          motors=[tod_pb2.Motor(torque_nm=float("nan"))])
    with pytest.raises(codec.BadMessage, match=r"motors\.torque_nm"):
        codec.decode(tod_pb2.Telemetry, t.SerializeToString())


@pytest.mark.parametrize("vid", ["van-1", "A_b-9", "x" * 64])
def test_valid_vehicle_ids(vid: str) -> None:
    assert keys.valid_vehicle_id(vid)
    assert keys.parse_vehicle_key(keys.vehicle_key(vid, keys.TELEMETRY), keys.TELEMETRY) == vid


@pytest.mark.parametrize("vid", ["", "x" * 65, "a/b", "a*", "$x", "../x", "van 1", "vän"])
def test_hostile_vehicle_ids(vid: str) -> None:
    assert not keys.valid_vehicle_id(vid)
    with pytest.raises(ValueError):
        keys.vehicle_key(vid, keys.TELEMETRY)
    assert keys.parse_vehicle_key(f"tod/{vid}/telemetry", keys.TELEMETRY) is None


def test_key_parsing_is_exact() -> None:
    assert keys.parse_vehicle_key("tod/van-1/telemetry/raw", keys.TELEMETRY) is None
    assert keys.parse_vehicle_key("tod/van-1/telemetry/raw", keys.TELEMETRY_RAW) == "van-1"
    assert keys.parse_vehicle_key("tod/a/b/telemetry", keys.TELEMETRY) is None



def test_the_key_caches_give_the_uncached_answers_and_stay_bounded(monkeypatch: pytest.MonkeyPatch) -> None:
    """The parse of a key and the validity of an id are cached (positive answers only, bounded): the same key
    asked for another stream, a hostile id asked again, a str subclass, every answer as without the cache."""
    monkeypatch.setattr(keys, "MAX_CACHED_KEYS", 8)
    keys._PARSED_KEYS.clear()
    keys._VALID_IDS.clear()
    for _ in range(2):  # the second round answers from the caches
        assert keys.parse_vehicle_key("tod/van-1/telemetry/raw", keys.TELEMETRY_RAW) == "van-1"
        assert keys.parse_vehicle_key("tod/van-1/telemetry/raw", keys.TELEMETRY) is None
        assert keys.parse_vehicle_key("tod/van-1/telemetry", keys.TELEMETRY) == "van-1"
        assert keys.parse_vehicle_key("tod/van-1/telemetry", keys.CMD_OPERATOR) is None
        assert keys.parse_vehicle_key("tod/mitm/telemetry", keys.TELEMETRY) is None
        assert keys.parse_vehicle_key("tod/a b/telemetry", keys.TELEMETRY) is None
        assert not keys.valid_vehicle_id("mitm") and not keys.valid_vehicle_id("a/b")
    assert "mitm" not in keys._VALID_IDS and "a b" not in keys._VALID_IDS  # only positive answers are kept

    class Sneaky(str):
        def __eq__(self, other: object) -> bool:
            return True

        __hash__ = str.__hash__

    assert not keys.valid_vehicle_id(Sneaky("a/b"))
    assert keys.valid_vehicle_id(Sneaky("van-2")) and all(type(k) is str for k in keys._VALID_IDS)
    for i in range(50):  # a flood of distinct valid keys: the caches never exceed their bound
        assert keys.parse_vehicle_key(f"tod/v{i}/telemetry", keys.TELEMETRY) == f"v{i}"
        assert len(keys._PARSED_KEYS) <= 8 and len(keys._VALID_IDS) <= 8
    assert keys.parse_vehicle_key("tod/van-1/telemetry", keys.TELEMETRY) == "van-1"

# -- bounded physical ranges (issue 11) -------------------------------------------------------------
def _valid(kind: str) -> tod_pb2.ControlCommand | tod_pb2.Telemetry | tod_pb2.ContextEvent | tod_pb2.Alert:
    h = codec.header("van-1", 1, 1.0)
    if kind == "ControlCommand":
        return tod_pb2.ControlCommand(header=h)
    if kind == "ContextEvent":
        return tod_pb2.ContextEvent(header=h)
    if kind == "Alert":
        return tod_pb2.Alert(header=h)
    return tod_pb2.Telemetry(header=h, motors=[tod_pb2.Motor()], echo=tod_pb2.CommandEcho())


def _target(msg: object, kind: str) -> object:
    """The (sub)message holding the fields of ``kind``."""
    m = msg
    if kind == "Header":
        return m.header  # type: ignore[attr-defined]
    if kind == "Motor":
        return m.motors[0]  # type: ignore[attr-defined]
    if kind == "CommandEcho":
        return m.echo  # type: ignore[attr-defined]
    return m


_OWNER = {"Header": "Telemetry", "Motor": "Telemetry", "CommandEcho": "Telemetry"}
_BOUNDS = [(kind, name, lo, hi) for kind, fields in codec.RANGES.items() for name, (lo, hi) in fields.items()]


def _set(target: object, name: str, value: float) -> None:
    field = target.DESCRIPTOR.fields_by_name[name]  # type: ignore[attr-defined]
    if field.is_repeated:
        getattr(target, name).append(value)
    else:
        setattr(target, name, value)


@pytest.mark.parametrize(("kind", "name", "lo", "hi"), _BOUNDS, ids=[f"{k}.{n}" for k, n, _, _ in _BOUNDS])
def test_every_numeric_field_is_bounded(kind: str, name: str, lo: float, hi: float) -> None:
    assert lo <= 0 <= hi  # an unset field (0) is always valid
    top = _OWNER.get(kind, kind)
    cls = type(_valid(top))
    field = _target(_valid(top), kind).DESCRIPTOR.fields_by_name[name]  # type: ignore[attr-defined]
    for edge in (lo, hi):  # the bounds themselves are accepted
        msg = _valid(top)
        _set(_target(msg, kind), name, edge)
        got = codec.decode(cls, msg.SerializeToString(), key_vehicle="van-1")
        assert got == msg
    if field.type in (field.TYPE_DOUBLE, field.TYPE_FLOAT):
        outside: list[float] = [hi * 1.01 + 1e-3, lo * 1.01 - 1e-3]
    else:  # integers: one past each bound the wire type can carry (uint64 has no -1)
        outside = [hi + 1, *([] if field.type == field.TYPE_UINT64 else [lo - 1])]
    for bad in outside:
        msg = _valid(top)
        _set(_target(msg, kind), name, bad)
        with pytest.raises(codec.BadMessage) as err:
            codec.decode(cls, msg.SerializeToString(), key_vehicle="van-1")
        assert err.value.reason == "out_of_range" and name in err.value.detail


def test_the_regressions_of_issue_11_are_rejected() -> None:
    t = tod_pb2.Telemetry(header=codec.header("van-1", 1, 0.1), yaw_rate_radps=1e200)
    with pytest.raises(codec.BadMessage, match="yaw_rate_radps") as err:
        codec.decode(tod_pb2.Telemetry, t.SerializeToString())
    assert err.value.reason == "out_of_range"
    t = tod_pb2.Telemetry(header=codec.header("van-1", 1, 0.1, 2**63 - 1))
    with pytest.raises(codec.BadMessage, match="t_wall_ns") as err:
        codec.decode(tod_pb2.Telemetry, t.SerializeToString())
    assert err.value.reason == "out_of_range"
    c = tod_pb2.ControlCommand(header=codec.header("van-1", 1, -0.1))
    with pytest.raises(codec.BadMessage, match="t_sim"):
        codec.decode(tod_pb2.ControlCommand, c.SerializeToString())


@pytest.mark.parametrize(("msg", "what"), [
    (tod_pb2.Telemetry(header=codec.header("van-1", 1, 0.1), motors=[tod_pb2.Motor()] * 9), "motors"),
    (tod_pb2.Telemetry(header=codec.header("van-1", 1, 0.1), wheel_speed_radps=[1.0] * 9), "wheel_speed_radps"),
    (tod_pb2.Telemetry(header=codec.header("van-1", 1, 0.1), faults=["x"] * 33), "faults"),
    (tod_pb2.Telemetry(header=codec.header("van-1", 1, 0.1), faults=["x" * 257]), "faults"),
    (tod_pb2.ContextEvent(header=codec.header("van-1", 1, 0.1), closed_edges=[tod_pb2.GridEdge()] * 257),
     "closed_edges"),
    (tod_pb2.ContextEvent(header=codec.header("van-1", 1, 0.1), event_id="e" * 257), "event_id"),
])
def test_counts_and_string_lengths_are_bounded(msg: object, what: str) -> None:
    with pytest.raises(codec.BadMessage, match=what) as err:
        codec.decode(type(msg), msg.SerializeToString())  # type: ignore[attr-defined,arg-type]
    assert err.value.reason == "out_of_range"
