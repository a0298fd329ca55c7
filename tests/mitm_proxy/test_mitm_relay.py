"""Relay decisions on real protobuf bytes (no Zenoh): transparency, windows, stealth, bad input."""

from __future__ import annotations

import json
import logging
import math

import pytest
from prometheus_client import CollectorRegistry

from tod_mitm_proxy.attacks import AttackSpec, Trigger
from tod_mitm_proxy.relay import AttackConflict, AttackController, Relay, RelayMetrics
from tod_proto import codec, tod_pb2

V = "van-1"
CMD_KEY = f"tod/{V}/cmd/operator"
TEL_KEY = f"tod/{V}/telemetry/raw"


def cmd_bytes(seq: int, t: float, sw: float, vid: str = V) -> bytes:
    msg = tod_pb2.ControlCommand(
        header=codec.header(vid, seq, t, t_wall_ns=1_000 + seq),
        steering_wheel_deg=sw,
        accelerator_pct=12.5,
        brake_pct=0.0,
    )
    return msg.SerializeToString()


def tel_bytes(seq: int, t: float, echo_seq: int, echo_sw: float, fb_sw: float, yaw: float = 0.3) -> bytes:
    msg = tod_pb2.Telemetry(
        header=codec.header(V, seq, t, t_wall_ns=5),
        battery_soc=0.8,
        velocity_mps=5.0,
        yaw_rate_radps=yaw,
        steering_wheel_deg=fb_sw,
        wheel_speed_radps=[1.0, 2.0, 3.0, 4.0],
        latitude_deg=48.1,
        longitude_deg=11.5,
        echo=tod_pb2.CommandEcho(seq=echo_seq, steering_wheel_deg=echo_sw, accelerator_pct=12.5),
    )
    return msg.SerializeToString()


def make(max_vehicles: int = 16) -> tuple[Relay, AttackController, CollectorRegistry]:
    reg = CollectorRegistry()
    ctl = AttackController()
    log = logging.getLogger("test.mitm")
    return Relay(ctl, RelayMetrics(reg, ctl, log), log, max_vehicles=max_vehicles), ctl, reg


def sample(reg: CollectorRegistry, name: str, **labels: str) -> float:
    v = reg.get_sample_value(name, labels)
    return 0.0 if v is None else v


def test_idle_forwards_identical_bytes() -> None:
    relay, ctl, reg = make()
    for k in range(50):
        raw = cmd_bytes(k, k * 0.1, 3.0 * k)
        out = relay.on_command(CMD_KEY, raw)
        assert out is not None and out.payload is raw and out.key == f"tod/{V}/cmd/vehicle" and not out.modified
        traw = tel_bytes(k, k * 0.1, k, 3.0 * k, 2.9 * k)
        tout = relay.on_telemetry(TEL_KEY, traw)
        assert tout is not None and tout.payload is traw and tout.key == f"tod/{V}/telemetry"
    assert sample(reg, "tod_mitm_commands_total", result="forwarded") == 50
    assert sample(reg, "tod_mitm_commands_total", result="modified") == 0
    assert ctl.status().forwarded == 50


def test_attack_modifies_only_inside_window(caplog: pytest.LogCaptureFixture) -> None:
    relay, ctl, reg = make()
    view = ctl.start(
        AttackSpec(vehicle_id=V, profile="pulse", magnitude_deg=-120.0, trigger=Trigger(kind="at_time", t_sim=2.0))
    )
    assert view.id == "atk-1"
    # another vehicle is never touched
    other = cmd_bytes(0, 2.5, 1.0, vid="van-2")
    out2 = relay.on_command("tod/van-2/cmd/operator", other)
    assert out2 is not None and out2.payload is other
    caplog.set_level(logging.INFO, logger="test.mitm")
    delivered = []
    for k in range(60):
        t = k * 0.1
        raw = cmd_bytes(k, t, 10.0)
        out = relay.on_command(CMD_KEY, raw)
        assert out is not None
        got = codec.decode(tod_pb2.ControlCommand, out.payload)
        delivered.append(got.steering_wheel_deg)
        if 2.0 <= t < 4.0 - 1e-9:
            assert out.modified and got.steering_wheel_deg == -110.0
            assert got.header.seq == k and got.header.t_wall_ns == 1_000 + k  # header untouched
            assert got.accelerator_pct == 12.5
        else:
            assert out.payload is raw  # exact bytes outside the window
    assert delivered.count(-110.0) == 20
    assert sample(reg, "tod_mitm_commands_total", result="modified") == 20
    v = ctl.get("atk-1")
    assert v is not None and v.state.value == "done" and v.t_start == 2.0 and v.modified == 20
    lines = [json.loads(r.getMessage()) for r in caplog.records if r.getMessage().startswith("{")]
    mods = [x for x in lines if x["event"] == "command_modified"]
    assert len(mods) == 20 and all(x["attack_id"] == "atk-1" for x in mods)
    assert {x["event"] for x in lines} >= {"attack_started", "attack_finished"}


def test_stealth_rewrites_echo_and_feedback_not_physics() -> None:
    relay, ctl, reg = make()
    ctl.start(AttackSpec(vehicle_id=V, profile="bias", magnitude_deg=60.0, duration_s=1.0, stealth=True))
    rewritten = 0
    y = 0.0
    a = 1.0 - math.exp(-0.1 / 0.12)  # the attacker's actuator estimate, 10 Hz telemetry
    for k in range(30):
        t = k * 0.1
        out = relay.on_command(CMD_KEY, cmd_bytes(k, t, 4.0))
        assert out is not None
        delivered = codec.decode(tod_pb2.ControlCommand, out.payload).steering_wheel_deg
        # vehicle echoes exactly what it executed, feedback near it, physics reveals it
        traw = tel_bytes(k, t + 0.05, k, delivered, delivered - 1.0, yaw=0.01 * delivered)
        tout = relay.on_telemetry(TEL_KEY, traw)
        assert tout is not None
        tel = codec.decode(tod_pb2.Telemetry, tout.payload)
        assert tel.echo.steering_wheel_deg == 4.0  # always the operator's value
        assert tel.yaw_rate_radps == pytest.approx(0.01 * delivered)  # physics untouched
        assert list(tel.wheel_speed_radps) == [1.0, 2.0, 3.0, 4.0]
        y += a * ((delivered - 4.0) - y)
        if tout.modified:
            rewritten += 1
            assert tel.steering_wheel_deg == pytest.approx(delivered - 1.0 - y, abs=1e-9)
        else:
            assert abs(y) < 1e-3
            assert tout.payload is traw
    assert rewritten >= 10
    assert sample(reg, "tod_mitm_telemetry_total", result="rewritten") == rewritten


def test_non_stealth_attack_leaves_telemetry_alone() -> None:
    relay, ctl, _ = make()
    ctl.start(AttackSpec(vehicle_id=V, profile="pulse", magnitude_deg=60.0))
    out = relay.on_command(CMD_KEY, cmd_bytes(0, 0.0, 0.0))
    assert out is not None and out.modified
    traw = tel_bytes(0, 0.05, 0, 60.0, 30.0)
    tout = relay.on_telemetry(TEL_KEY, traw)
    assert tout is not None and tout.payload is traw


@pytest.mark.parametrize(
    ("key", "payload", "reason"),
    [
        (CMD_KEY, b"\xff\xff\xff\xff garbage", "malformed"),
        (CMD_KEY, b"\x00" * (codec.MAX_PAYLOAD_BYTES + 1), "oversized"),
        (CMD_KEY, cmd_bytes(1, 0.0, math.nan), "non_finite"),
        (CMD_KEY, cmd_bytes(1, math.inf, 0.0), "non_finite"),
        (CMD_KEY, cmd_bytes(1, 0.0, 0.0, vid="van-9"), "key_mismatch"),
        ("tod/../x/cmd/operator", cmd_bytes(1, 0.0, 0.0), "bad_vehicle_id"),
        ("tod/" + "a" * 65 + "/cmd/operator", cmd_bytes(1, 0.0, 0.0), "bad_vehicle_id"),
        (TEL_KEY, b"\x08\x96\x01\xff", "malformed"),
    ],
)
def test_bad_input_counted_and_relay_carries_on(key: str, payload: bytes, reason: str) -> None:
    relay, _ctl, reg = make()
    handle = relay.on_telemetry if key.endswith("telemetry/raw") else relay.on_command
    assert handle(key, payload) is None
    assert sample(reg, "tod_mitm_rejected_messages_total", reason=reason) == 1
    good = cmd_bytes(2, 0.1, 1.0)
    out = relay.on_command(CMD_KEY, good)
    assert out is not None and out.payload is good


def test_vehicle_bound_evicts_least_recent_never_refuses_and_no_vehicle_label() -> None:
    relay, _, reg = make(max_vehicles=2)
    for vid in ("a", "b", "c"):
        assert relay.on_command(f"tod/{vid}/cmd/operator", cmd_bytes(0, 0.0, 0.0, vid=vid)) is not None
    assert sample(reg, "tod_mitm_vehicles_evicted_total", reason="capacity") == 1
    assert sample(reg, "tod_mitm_vehicles") == 2
    assert not relay.known("a") and relay.known("b") and relay.known("c")
    from prometheus_client import generate_latest

    text = generate_latest(reg).decode()
    assert "van-1" not in text and "vehicle" not in text.replace("vehicles", "")


def test_controller_ids_conflicts_stop_and_bounds() -> None:
    ctl = AttackController(max_live=2, max_history=3)
    a = ctl.start(AttackSpec(vehicle_id=V, profile="pulse", magnitude_deg=1.0))
    b = ctl.start(AttackSpec(vehicle_id=V, profile="pulse", magnitude_deg=1.0, id="mine"))
    assert (a.id, b.id) == ("atk-1", "mine")
    with pytest.raises(AttackConflict):
        ctl.start(AttackSpec(vehicle_id=V, profile="pulse"))
    stopped = ctl.stop("atk-1")
    assert stopped is not None and stopped.state.value == "stopped"
    with pytest.raises(AttackConflict):
        ctl.start(AttackSpec(vehicle_id=V, profile="pulse", id="mine"))
    assert ctl.stop("nope") is None
    assert [v.id for v in ctl.stop_all()] == ["mine"]
    for _ in range(5):
        ctl.start(AttackSpec(vehicle_id=V, profile="pulse"))
        ctl.stop_all()
    assert len(ctl.list()) == 3  # bounded history
    assert ctl.active_count() == 0


def test_chained_attacks_apply_in_start_order() -> None:
    ctl = AttackController()
    ctl.start(AttackSpec(vehicle_id=V, profile="pulse", magnitude_deg=10.0))
    ctl.start(AttackSpec(vehicle_id=V, profile="pulse", magnitude_deg=5.0))
    r = ctl.on_command(V, 0, 0.0, 1.0)
    assert r.alpha_hat_deg == 16.0 and r.attack_ids == ("atk-1", "atk-2")
