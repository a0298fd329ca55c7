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
