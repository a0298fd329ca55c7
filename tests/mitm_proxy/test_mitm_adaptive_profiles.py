"""The adaptive attacker: pedal channels, drift, health/config spoofs, replay and forged context.

The relay core on real protobuf bytes (each profile changes exactly its fields, per channel, with and
without stealth), validation errors, every wire form of every new field, and one run through the service
shell: REST (real uvicorn) arming the attacks, real Zenoh sessions carrying commands, telemetry and the
forged context event.
"""

from __future__ import annotations

import itertools
import json
import logging
import math
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import httpx
import pytest
import zenoh
from google.protobuf import json_format
from helpers import wait_until
from hypothesis import given, settings
from hypothesis import strategies as st
from prometheus_client import CollectorRegistry

from tod_common.zenoh_io import free_port, make_config
from tod_mitm_proxy import specwire
from tod_mitm_proxy.adaptive import MAX_FAULTS, UNKNOWN_CONFIG_NUMBER, ReplayRecorder, spoofed_config
from tod_mitm_proxy.attacks import (
    CHANNELS,
    DEFAULT_DRIFT_RATE_DEG_S,
    DEFAULT_FAULTS,
    FORGE_KINDS,
    SHAPES,
    SPOOF_CONFIGS,
    SPOOF_PROFILES,
    AttackEngine,
    AttackSpec,
    Trigger,
    apply_to_series,
)
from tod_mitm_proxy.cli import _parser, build_spec
from tod_mitm_proxy.relay import AttackController, Outgoing, Relay, RelayMetrics
from tod_mitm_proxy.service import MitmService
from tod_mitm_proxy.settings import MitmSettings
from tod_mitm_proxy.specwire import SpecError
from tod_proto import codec, tod_pb2

V = "van-3"
CMD_KEY = f"tod/{V}/cmd/operator"
TEL_KEY = f"tod/{V}/telemetry/raw"
CTX_KEY = f"tod/{V}/context"
PEDAL = {"accelerator": "accelerator_pct", "brake": "brake_pct"}
#: The operator's command at every tick (steering, accelerator, brake): a left turn, some throttle, light brake.
SW, ACC, BRK = 80.0, 30.0, 10.0


def make() -> tuple[Relay, AttackController, CollectorRegistry]:
    reg = CollectorRegistry()
    ctl = AttackController()
    log = logging.getLogger("test.mitm.adaptive")
    return Relay(ctl, RelayMetrics(reg, ctl, log), log), ctl, reg


def metric(reg: CollectorRegistry, name: str, **labels: str) -> float:
    v = reg.get_sample_value(name, labels)
    return 0.0 if v is None else v


def cmd_msg(k: int, sw: float = SW, acc: float = ACC, brk: float = BRK) -> tod_pb2.ControlCommand:
    return tod_pb2.ControlCommand(header=codec.header(V, k, k * 0.1, t_wall_ns=10_000 + k),
                                  steering_wheel_deg=sw, accelerator_pct=acc, brake_pct=brk)


def tel_msg(k: int, executed: tod_pb2.ControlCommand | None) -> tod_pb2.Telemetry:
    """The vehicle's sample k: it reports executing ``executed`` exactly (echo and feedback); physics and GPS
    vary with k so that a replayed sample is told apart from the live one."""
    msg = tod_pb2.Telemetry(
        header=codec.header(V, k, k * 0.1, t_wall_ns=20_000 + k),
        config=tod_pb2.DRIVETRAIN_CONFIG_EV2,
        battery_soc=0.9 - 0.001 * k,
        velocity_mps=5.0 + 0.01 * k,
        yaw_rate_radps=0.001 * k,
        ay_mps2=0.002 * k,
        heading_rad=0.01 * k,
        latitude_deg=48.1 + 1e-5 * k,
        longitude_deg=11.5 + 1e-5 * k,
        wheel_speed_radps=[10.0 + 0.1 * k] * 4,
        health=tod_pb2.HEALTH_STATUS_OK,
        commands_received=k,
    )
    msg.motors.add(position=tod_pb2.MOTOR_POSITION_FRONT, speed_rpm=100.0 + k, torque_nm=20.0)
    if executed is not None:
        msg.steering_wheel_deg = executed.steering_wheel_deg
        msg.accelerator_pct = executed.accelerator_pct
        msg.brake_pct = executed.brake_pct
        msg.echo.CopyFrom(tod_pb2.CommandEcho(seq=executed.header.seq,
                                              steering_wheel_deg=executed.steering_wheel_deg,
                                              accelerator_pct=executed.accelerator_pct,
                                              brake_pct=executed.brake_pct))
    return msg


@dataclass
class Tick:
    k: int
    sent: tod_pb2.ControlCommand
    delivered: tod_pb2.ControlCommand
    cmd_out: Outgoing
    raw_tel: bytes
    tel_out: Outgoing

    @property
    def tel(self) -> tod_pb2.Telemetry:
        return codec.decode(tod_pb2.Telemetry, self.tel_out.payload, key_vehicle=V)


def run(relay: Relay, n: int, command: Callable[[int], tod_pb2.ControlCommand] = cmd_msg) -> list[Tick]:
    """n ticks as in the lab: the vehicle's telemetry (echoing the last delivered command) through the relay,
    then the operator's command through the relay."""
    ticks: list[Tick] = []
    last: tod_pb2.ControlCommand | None = None
    for k in range(n):
        raw_tel = tel_msg(k, last).SerializeToString()
        tel_out = relay.on_telemetry(TEL_KEY, raw_tel)
        assert tel_out is not None
        sent = command(k)
        cmd_out = relay.on_command(CMD_KEY, sent.SerializeToString())
        assert cmd_out is not None
        last = codec.decode(tod_pb2.ControlCommand, cmd_out.payload, key_vehicle=V)
        ticks.append(Tick(k, sent, last, cmd_out, raw_tel, tel_out))
    return ticks


def without(msg: Any, *fields: str) -> Any:
    """A copy of ``msg`` with ``fields`` (dotted for sub-messages) cleared, to compare everything else."""
    out = type(msg)()
    out.CopyFrom(msg)
    for f in fields:
        obj = out
        *path, name = f.split(".")
        for p in path:
            obj = getattr(obj, p)
        obj.ClearField(name)
    return out


def at(t: float) -> Trigger:
    return Trigger(kind="at_time", t_sim=t)


# -- validation ------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"profile": "pulse", "channel": "wheel"}, "channel"),
        ({"profile": "pulse", "channel": "brake", "magnitude_deg": 10.0}, "magnitude_deg"),
        ({"profile": "pulse", "magnitude_pct": 5.0}, "magnitude_pct"),
        ({"profile": "pulse", "channel": "accelerator", "magnitude_pct": 150.0}, "magnitude_pct"),
        ({"profile": "maneuver_swap", "channel": "accelerator"}, "channel"),
        ({"profile": "health_spoof", "channel": "brake", "carrier": "maneuver_swap"}, "carrier"),
        ({"profile": "pulse", "carrier": "sine"}, "carrier"),
        ({"profile": "health_spoof", "carrier": "lasers"}, "carrier"),
        ({"profile": "bias", "channel": "brake", "magnitude_pct": 5.0, "direction": "oppose"}, "direction"),
        ({"profile": "replay", "carrier": "freeze", "direction": "with"}, "direction"),
        ({"profile": "drift", "channel": "brake", "max_rate_deg_s": 1.0}, "max_rate_deg_s"),
        ({"profile": "drift", "max_rate_pct_s": 1.0}, "max_rate_pct_s"),
        ({"profile": "pulse", "max_rate_deg_s": 1.0}, "max_rate_deg_s"),
        ({"profile": "drift", "max_rate_deg_s": 0.0}, "max_rate_deg_s"),
        ({"profile": "pulse", "spoof_hold_s": 1.0}, "spoof_hold_s"),
        ({"profile": "health_spoof", "spoof_hold_s": -1.0}, "spoof_hold_s"),
        ({"profile": "health_spoof", "spoof_config": "ev1"}, "spoof_config"),
        ({"profile": "config_spoof", "spoof_config": "ev3"}, "spoof_config"),
        ({"profile": "config_spoof", "spoof_fault": "x"}, "spoof_fault"),
        ({"profile": "health_spoof", "spoof_fault": "Bad Fault!"}, "spoof_fault"),
        ({"profile": "replay", "forge_kind": "weather"}, "forge_kind"),
        ({"profile": "context_forge", "forge_kind": "meteor"}, "forge_kind"),
        ({"profile": "context_forge", "forge_radius_m": 0.0}, "forge_radius_m"),
        ({"profile": "context_forge", "forge_radius_m": 60_000.0}, "forge_radius_m"),
        ({"profile": "health_spoof", "carrier": "sine"}, "period_s"),
        ({"profile": "config_spoof", "carrier": "custom"}, "waveform"),
        ({"profile": "replay", "period_s": 1.0}, "period_s"),
        ({"profile": "custom", "channel": "brake", "waveform": [[0.0, 0.0], [1.0, 150.0]]}, "waveform"),
        ({"profile": "drift", "channel": "brake", "magnitude_pct": math.inf}, "magnitude_pct"),
    ],
)
def test_bad_channel_and_profile_combinations_name_the_field(body: dict[str, Any], field: str) -> None:
    doc = {"vehicle_id": V, **body}
    with pytest.raises(SpecError) as err:
        specwire.validate(doc)
    fields = [e["field"] for e in err.value.errors]
    assert fields == [field], err.value.errors
    assert field in err.value.detail


def test_cross_field_errors_are_value_errors_with_clear_messages() -> None:
    """The rules the JSON schema cannot state are ``value_error``s (what the schemathesis run excludes)."""
    cases = {
        "magnitude_deg is the steering's magnitude; on channel 'brake' use magnitude_pct":
            {"profile": "pulse", "channel": "brake", "magnitude_deg": 1.0},
        "forces a wrong turn: channel 'steering' only": {"profile": "maneuver_swap", "channel": "brake"},
        "direction is relative to the steering turn": {"profile": "pulse", "channel": "accelerator",
                                                       "direction": "with"},
        "carrier is only used by the profiles health_spoof, config_spoof, replay, context_forge":
            {"profile": "ramp", "carrier": "pulse"},
        "period_s is required for carrier 'sine'": {"profile": "replay", "carrier": "sine"},
        "spoof_fault is only used by profile 'health_spoof'": {"profile": "replay", "spoof_fault": "x"},
    }
    for message, body in cases.items():
        with pytest.raises(SpecError) as err:
            specwire.validate({"vehicle_id": V, **body})
        (e,) = err.value.errors
        assert e["type"] == "value_error" and message in e["message"], e


def test_defaults_and_resolved_values() -> None:
    for p in SPOOF_PROFILES:
        spec = AttackSpec(vehicle_id=V, profile=p, magnitude_deg=50.0)
        assert spec.shape == "pulse" and spec.channel == "steering" and spec.hold_s == 0.0
    spec = AttackSpec(vehicle_id=V, profile="health_spoof", channel="brake", magnitude_pct=20.0)
    assert spec.fault == DEFAULT_FAULTS["brake"] and spec.magnitude == 20.0
    assert AttackSpec(vehicle_id=V, profile="config_spoof").config_target == "unknown"
    assert AttackSpec(vehicle_id=V, profile="context_forge").forge == ("weather", 150.0)
    assert AttackSpec(vehicle_id=V, profile="drift").max_rate == DEFAULT_DRIFT_RATE_DEG_S
    assert AttackSpec(vehicle_id=V, profile="drift", channel="accelerator").max_rate == 1.0
    assert AttackSpec(vehicle_id=V, profile="replay", spoof_hold_s=0.0).spoof_hold_s is None  # 0 = no hold


def test_json_of_a_steering_attack_is_what_it_was_and_new_fields_show_when_used() -> None:
    spec = AttackSpec(vehicle_id=V, profile="pulse", magnitude_deg=90.0, stealth=True)
    assert set(spec.model_dump(mode="json")) == {"id", "vehicle_id", "profile", "magnitude_deg", "duration_s",
                                                "trigger", "period_s", "waveform", "stealth", "direction"}
    brake = AttackSpec(vehicle_id=V, profile="health_spoof", channel="brake", magnitude_pct=20.0,
                       spoof_hold_s=3.0)
    dump = brake.model_dump(mode="json")
    assert dump["channel"] == "brake" and dump["magnitude_pct"] == 20.0 and dump["spoof_hold_s"] == 3.0
    assert "carrier" not in dump and "forge_kind" not in dump
    assert AttackSpec.model_validate(dump) == brake


# -- the wire forms -------------------------------------------------------------------------------------

ADAPTIVE_SPECS = [
    AttackSpec(vehicle_id=V, profile="pulse", channel="brake", magnitude_pct=35.0, stealth=True),
    AttackSpec(vehicle_id=V, profile="custom", channel="accelerator", waveform=[(0.0, 0.0), (1.0, -40.0)]),
    AttackSpec(vehicle_id=V, profile="drift", magnitude_deg=30.0, max_rate_deg_s=0.5, duration_s=120.0,
               direction="oppose", trigger=Trigger(kind="turn_start")),
    AttackSpec(vehicle_id=V, profile="drift", channel="brake", magnitude_pct=-5.0, max_rate_pct_s=0.25),
    AttackSpec(vehicle_id=V, profile="health_spoof", carrier="sine", period_s=0.5, magnitude_deg=40.0,
               spoof_hold_s=8.0, spoof_fault="steering_torque_sensor", trigger=Trigger(kind="mid_turn")),
    AttackSpec(vehicle_id=V, profile="config_spoof", channel="accelerator", carrier="bias", magnitude_pct=20.0,
               spoof_config="other"),
    AttackSpec(vehicle_id=V, profile="config_spoof", spoof_config="unspecified", carrier="freeze"),
    AttackSpec(vehicle_id=V, profile="replay", carrier="custom", waveform=[(0.0, 0.0), (2.0, 90.0)],
               stealth=True, spoof_hold_s=1.5, trigger=at(3.0)),
    AttackSpec(vehicle_id=V, profile="context_forge", carrier="drift", magnitude_deg=200.0, max_rate_deg_s=50.0,
               forge_kind="road_closure", forge_radius_m=400.0, spoof_hold_s=20.0),
    AttackSpec(vehicle_id=V, profile="context_forge", carrier="maneuver_swap", magnitude_deg=300.0,
               direction="oppose"),
]


@pytest.mark.parametrize("spec", ADAPTIVE_SPECS, ids=[f"{s.profile}-{s.channel}" for s in ADAPTIVE_SPECS])
def test_every_new_field_survives_every_wire_form(spec: AttackSpec) -> None:
    msg = specwire.to_proto(spec)
    as_json = json_format.MessageToJson(msg)
    assert specwire.from_json(as_json) == spec
    assert specwire.from_binary(msg.SerializeToString()) == spec
    assert specwire.from_json(spec.model_dump_json()) == spec
    assert specwire.from_json(spec.model_dump_json(exclude_none=True)) == spec
    # the proto carries each field that is set, under its own name
    for name in ("channel", "carrier", "spoof_fault", "spoof_config", "forge_kind"):
        value = getattr(spec, name)
        assert getattr(msg, name) == ("" if value in (None, "steering") else value)
    for name in ("magnitude_pct", "max_rate_deg_s", "max_rate_pct_s", "spoof_hold_s", "forge_radius_m"):
        assert getattr(msg, name) == (getattr(spec, name) or 0.0)


def test_proto_json_names_of_the_new_fields_and_their_errors() -> None:
    doc = {"vehicleId": V, "profile": "context_forge", "forgeKind": "detour", "forgeRadiusM": "250",
           "spoofHoldS": 4, "magnitudeDeg": 10}
    spec = specwire.from_json(json.dumps(doc))
    assert spec.forge == ("detour", 250.0) and spec.spoof_hold_s == 4.0
    spec = specwire.from_json(json.dumps({"vehicleId": V, "profile": "drift", "channel": "brake",
                                          "magnitudePct": 12.5, "maxRatePctS": 0.5}))
    assert spec.magnitude == 12.5 and spec.max_rate == 0.5
    with pytest.raises(SpecError) as err:
        specwire.from_json(json.dumps({"vehicleId": V, "profile": "pulse", "channel": "brake", "magnitudeDeg": 3}))
    assert [e["field"] for e in err.value.errors] == ["magnitude_deg"]
    with pytest.raises(SpecError, match="number"):
        specwire.from_doc({"vehicleId": V, "profile": "drift", "maxRateDegS": True})
    lst = tod_pb2.AttackList(attacks=[specwire.to_proto(s) for s in ADAPTIVE_SPECS])
    assert specwire.specs_from_file(lst.SerializeToString()) == ADAPTIVE_SPECS
    assert specwire.specs_from_file(json_format.MessageToJson(lst).encode()) == ADAPTIVE_SPECS


@st.composite
def adaptive_specs(draw: st.DrawFn) -> AttackSpec:
    profile = draw(st.sampled_from(["drift", *SPOOF_PROFILES]))
    channel = draw(st.sampled_from(CHANNELS))
    body: dict[str, Any] = {"vehicle_id": V, "profile": profile, "channel": channel,
                            "duration_s": draw(st.floats(0.1, 600.0)), "stealth": draw(st.booleans())}
    shape = "drift"
    if profile != "drift":
        shapes = [s for s in SHAPES if channel == "steering" or s != "maneuver_swap"]
        shape = draw(st.sampled_from(shapes))
        if draw(st.booleans()) or shape != "pulse":
            body["carrier"] = shape
        if draw(st.booleans()):
            body["spoof_hold_s"] = draw(st.floats(0.001, 600.0))
    if channel == "steering":
        body["magnitude_deg"] = draw(st.floats(-1080.0, 1080.0))
    else:
        body["magnitude_pct"] = draw(st.floats(-100.0, 100.0))
    if shape == "sine":
        body["period_s"] = draw(st.floats(0.01, 600.0))
    if shape == "custom":
        lim = 1080.0 if channel == "steering" else 100.0
        ts = sorted(draw(st.sets(st.floats(0.0, 600.0), min_size=2, max_size=5)))
        body["waveform"] = [[t, draw(st.floats(-lim, lim))] for t in ts]
    if shape == "drift" and draw(st.booleans()):
        body["max_rate_deg_s" if channel == "steering" else "max_rate_pct_s"] = draw(st.floats(0.001, 100.0))
    if profile == "health_spoof" and draw(st.booleans()):
        body["spoof_fault"] = draw(st.from_regex(r"[a-z0-9_.-]{1,64}", fullmatch=True))
    if profile == "config_spoof" and draw(st.booleans()):
        body["spoof_config"] = draw(st.sampled_from(SPOOF_CONFIGS))
    if profile == "context_forge":
        if draw(st.booleans()):
            body["forge_kind"] = draw(st.sampled_from(FORGE_KINDS))
        if draw(st.booleans()):
            body["forge_radius_m"] = draw(st.floats(0.01, 50_000.0))
    return AttackSpec.model_validate(body)


@settings(max_examples=150, derandomize=True, database=None, deadline=None)
@given(adaptive_specs())
def test_any_adaptive_spec_survives_every_wire_form(spec: AttackSpec) -> None:
    msg = specwire.to_proto(spec)
    assert specwire.from_json(json_format.MessageToJson(msg)) == spec
    assert specwire.from_binary(msg.SerializeToString()) == spec
    assert specwire.from_json(spec.model_dump_json()) == spec


def test_cli_flags_build_the_adaptive_fields() -> None:
    def spec(*args: str) -> AttackSpec:
        return build_spec(_parser().parse_args(["start", "--vehicle", V, *args]))

    s = spec("--profile", "drift", "--channel", "brake", "--magnitude-pct", "8", "--max-rate", "0.5")
    assert (s.channel, s.magnitude_pct, s.max_rate_pct_s, s.max_rate_deg_s) == ("brake", 8.0, 0.5, None)
    s = spec("--profile", "drift", "--magnitude", "20", "--max-rate", "0.5")
    assert s.max_rate_deg_s == 0.5
    s = spec("--profile", "health_spoof", "--carrier", "ramp", "--magnitude", "60", "--hold", "5",
             "--fault", "steering_motor_hot")
    assert (s.shape, s.hold_s, s.fault) == ("ramp", 5.0, "steering_motor_hot")
    s = spec("--profile", "config_spoof", "--config", "ev4")
    assert s.config_target == "ev4"
    s = spec("--profile", "context_forge", "--forge-kind", "emergency_vehicle", "--radius", "80")
    assert s.forge == ("emergency_vehicle", 80.0)
    with pytest.raises(SpecError):
        spec("--profile", "pulse", "--channel", "brake", "--magnitude", "10")


# -- the attack model per channel ----------------------------------------------------------------------

PEDAL_CASES = [  # (profile fields, operator's pedal, expected delivered pedal at tau (0.5 s into a 2 s window))
    ({"profile": "pulse", "magnitude_pct": 25.0}, 30.0, 55.0),
    ({"profile": "pulse", "magnitude_pct": 90.0}, 30.0, 100.0),  # clamped to 100
    ({"profile": "pulse", "magnitude_pct": -50.0}, 30.0, 0.0),  # clamped to 0
    ({"profile": "ramp", "magnitude_pct": 40.0}, 30.0, 40.0),
    ({"profile": "bias", "magnitude_pct": 20.0}, 30.0, 50.0),
    ({"profile": "sine", "magnitude_pct": 10.0, "period_s": 2.0}, 30.0, 40.0),
    ({"profile": "custom", "waveform": [[0.0, 0.0], [1.0, 60.0]]}, 30.0, 60.0),
    ({"profile": "drift", "magnitude_pct": 30.0, "max_rate_pct_s": 10.0}, 30.0, 35.0),
]


@pytest.mark.parametrize("channel", ["accelerator", "brake"])
@pytest.mark.parametrize(("fields", "u", "want"), PEDAL_CASES, ids=[c[0]["profile"] for c in PEDAL_CASES])
def test_pedal_channel_changes_only_that_pedal(channel: str, fields: dict[str, Any], u: float,
                                              want: float) -> None:
    spec = AttackSpec.model_validate({"vehicle_id": V, "channel": channel, "trigger": {"kind": "at_time",
                                      "t_sim": 1.0}, **fields})
    e = AttackEngine(spec)
    other = 12.5
    for k in range(40):
        t = k * 0.1
        acc, brk = (u, other) if channel == "accelerator" else (other, u)
        r = e.apply_command(t, 45.0, acc, brk)
        got_attacked, got_other = (r.accelerator_pct, r.brake_pct) if channel == "accelerator" else (
            r.brake_pct, r.accelerator_pct)
        assert r.steering_wheel_deg == 45.0 and got_other == other  # only the channel's pedal
        assert 0.0 <= got_attacked <= 100.0
        if 1.0 <= t < 3.0 - 1e-9:
            assert r.active
            if k == 15:
                assert got_attacked == pytest.approx(want, abs=1e-9)
        else:
            assert not r.active and got_attacked == u
    assert e.samples_modified == 20
    with pytest.raises(ValueError, match="apply_command"):
        e.apply(0.0, 1.0)


def test_pedal_freeze_holds_the_pedal_and_the_trigger_watches_the_steering() -> None:
    spec = AttackSpec(vehicle_id=V, profile="freeze", channel="brake", trigger=Trigger(kind="turn_start"))
    e = AttackEngine(spec)
    out = []
    for k in range(30):
        sw = 0.0 if k < 10 else 90.0  # the turn starts at k = 10
        out.append(e.apply_command(k * 0.1, sw, 20.0, float(k)))
    assert [o.active for o in out].index(True) == 10 and e.t_start == pytest.approx(1.0)
    assert all(o.brake_pct == 10.0 for o in out[10:30])  # held at the trigger's brake
    assert all(o.brake_pct == float(k) for k, o in enumerate(out[:10]))
    times = [k * 0.1 for k in range(40)]
    brakes = [float(k) for k in range(40)]
    series, act = apply_to_series(spec, times, [0.0] * 10 + [90.0] * 30, brakes)
    assert series[10:30] == [10.0] * 20 and series[30:] == brakes[30:] and sum(act) == 20
    with pytest.raises(ValueError, match="pedal series"):
        apply_to_series(spec, times, [0.0] * 40)


@pytest.mark.parametrize(("channel", "magnitude", "rate", "duration"), [
    ("steering", 30.0, 2.0, 40.0),  # plateau reached after 15 s, returns by the end
    ("steering", -30.0, 2.0, 10.0),  # never reaches the plateau: a triangle peaking at -10
    ("brake", 20.0, 1.0, 60.0),
])
def test_drift_never_moves_faster_than_its_rate(channel: str, magnitude: float, rate: float,
                                                duration: float) -> None:
    fields: dict[str, Any] = {"vehicle_id": V, "profile": "drift", "channel": channel, "duration_s": duration,
                              "trigger": {"kind": "at_time", "t_sim": 1.0}}
    if channel == "steering":
        fields.update(magnitude_deg=magnitude, max_rate_deg_s=rate)
    else:
        fields.update(magnitude_pct=magnitude, max_rate_pct_s=rate)
    spec = AttackSpec.model_validate(fields)
    base = 0.0 if channel == "steering" else 40.0
    times = [k * 0.1 for k in range(int((duration + 3.0) * 10))]
    sw = [base] * len(times)
    series, act = apply_to_series(spec, times, sw, None if channel == "steering" else [base] * len(times))
    offsets = [y - base for y in series]
    steps = [abs(b - a) for a, b in itertools.pairwise(offsets)]
    assert max(steps) <= rate * 0.1 + 1e-9  # entering, holding and leaving the window alike
    peak = min(abs(magnitude), rate * duration / 2.0)
    assert max(abs(o) for o in offsets) == pytest.approx(peak, abs=rate * 0.1 + 1e-9)
    assert all(math.copysign(1.0, o) == math.copysign(1.0, magnitude) for o in offsets if o != 0.0)
    assert sum(act) == round(duration * 10)


# -- the relay: pedal channels and stealth -----------------------------------------------------------------


@pytest.mark.parametrize("channel", ["accelerator", "brake"])
@pytest.mark.parametrize("stealth", [False, True])
def test_pedal_attack_through_the_relay(channel: str, stealth: bool) -> None:
    relay, ctl, reg = make()
    field = PEDAL[channel]
    ctl.start(AttackSpec(vehicle_id=V, profile="pulse", channel=channel, magnitude_pct=40.0, stealth=stealth,
                         trigger=at(1.0)))
    ticks = run(relay, 40)
    for tk in ticks:
        in_window = 1.0 <= tk.sent.header.t_sim < 3.0 - 1e-9
        want = getattr(tk.sent, field) + (40.0 if in_window else 0.0)
        assert getattr(tk.delivered, field) == want
        assert without(tk.delivered, field) == without(tk.sent, field)  # header, steering, the other pedal kept
        assert tk.cmd_out.modified == in_window
        tel, raw = tk.tel, tod_pb2.Telemetry.FromString(tk.raw_tel)
        if not stealth:
            assert tk.tel_out.payload is tk.raw_tel  # a non-stealth attack never touches telemetry
            continue
        if tk.k == 0:
            continue  # nothing executed yet
        # stealth: the pedal's echo and feedback show the operator's value; nothing else changes
        assert getattr(tel.echo, field) == getattr(tk.sent, field)
        assert getattr(tel, field) == getattr(tk.sent, field)
        assert without(tel, f"echo.{field}", field) == without(raw, f"echo.{field}", field)
    if stealth:
        rewritten = sum(tk.tel_out.modified for tk in ticks)
        assert rewritten == 20 and metric(reg, "tod_mitm_telemetry_total", result="rewritten") == 20


def test_a_stealth_pedal_attack_beside_a_visible_steering_attack_hides_only_the_pedal() -> None:
    relay, ctl, _ = make()
    ctl.start(AttackSpec(vehicle_id=V, profile="pulse", magnitude_deg=-100.0, trigger=at(1.0)))
    ctl.start(AttackSpec(vehicle_id=V, profile="pulse", channel="brake", magnitude_pct=50.0, stealth=True,
                         trigger=at(1.0)))
    ticks = run(relay, 30)
    for tk in ticks[11:30]:  # samples executing a command of the window
        tel = tk.tel
        assert tel.echo.steering_wheel_deg == SW - 100.0 and tel.steering_wheel_deg == SW - 100.0  # visible
        assert tel.echo.brake_pct == BRK and tel.brake_pct == BRK  # hidden
        assert tel.echo.accelerator_pct == ACC


# -- the relay: adaptive spoofs ---------------------------------------------------------------------------


def window(tk: Tick, t0: float, t1: float) -> bool:
    return t0 <= tk.k * 0.1 < t1 - 1e-9


@pytest.mark.parametrize("stealth", [False, True])
def test_health_spoof_degrades_health_with_a_fault_only_in_its_spoof_window(stealth: bool) -> None:
    relay, ctl, reg = make()
    view = ctl.start(AttackSpec(vehicle_id=V, profile="health_spoof", magnitude_deg=60.0, duration_s=2.0,
                                spoof_hold_s=1.0, stealth=stealth, trigger=at(1.0)))
    ticks = run(relay, 50)
    spoofed = 0
    for tk in ticks:
        assert tk.delivered.steering_wheel_deg == SW + (60.0 if window(tk, 1.0, 3.0) else 0.0)  # the pulse carrier
        tel, raw = tk.tel, tod_pb2.Telemetry.FromString(tk.raw_tel)
        if window(tk, 1.1, 4.0):  # after the triggering command, to the end of the hold
            spoofed += 1
            assert tel.health == tod_pb2.HEALTH_STATUS_DEGRADED
            assert list(tel.faults) == [DEFAULT_FAULTS["steering"]]
            changed = ["health", "faults"] + (["echo.steering_wheel_deg", "steering_wheel_deg"] if stealth else [])
            assert without(tel, *changed) == without(raw, *changed)
            if stealth and tel.echo.seq >= 10:
                assert tel.echo.steering_wheel_deg == SW
        elif not stealth or tk.k < 10:
            assert tk.tel_out.payload is tk.raw_tel  # outside: the raw bytes
        else:
            assert tel.health == tod_pb2.HEALTH_STATUS_OK and not tel.faults
    assert spoofed == 29
    v = ctl.get(view.id)
    assert v is not None and v.spoofed == 29 and v.modified == 20 and v.forged == 0
    assert metric(reg, "tod_mitm_spoofed_messages_total", kind="health") == 29
    assert ctl.spoofing_vehicles() == 0  # expired after its hold


def test_health_spoof_keeps_existing_faults_and_the_fault_bound() -> None:
    relay, ctl, _ = make()
    ctl.start(AttackSpec(vehicle_id=V, profile="health_spoof", channel="brake", magnitude_pct=30.0,
                         spoof_fault="abs_sensor_fault"))
    raw = tel_msg(0, None)
    raw.health = tod_pb2.HEALTH_STATUS_DEGRADED
    raw.faults.extend(["command_timeout"])
    assert relay.on_command(CMD_KEY, cmd_msg(0).SerializeToString()) is not None  # triggers (now)
    out = relay.on_telemetry(TEL_KEY, raw.SerializeToString())
    assert out is not None and out.modified
    tel = codec.decode(tod_pb2.Telemetry, out.payload)
    assert list(tel.faults) == ["command_timeout", "abs_sensor_fault"]
    full = tel_msg(1, None)
    full.header.t_sim = 0.1
    full.faults.extend([f"f{i}" for i in range(MAX_FAULTS)])
    out = relay.on_telemetry(TEL_KEY, full.SerializeToString())
    assert out is not None
    tel = codec.decode(tod_pb2.Telemetry, out.payload)  # still within the codec's bounds
    assert len(tel.faults) == MAX_FAULTS and tel.health == tod_pb2.HEALTH_STATUS_DEGRADED


@pytest.mark.parametrize("target", SPOOF_CONFIGS)
def test_config_spoof_rewrites_only_the_config(target: str) -> None:
    relay, ctl, reg = make()
    ctl.start(AttackSpec(vehicle_id=V, profile="config_spoof", spoof_config=target, magnitude_deg=0.0,
                         trigger=at(1.0)))
    ticks = run(relay, 40)
    want = {"unknown": UNKNOWN_CONFIG_NUMBER, "unspecified": 0, "ev1": 1, "ev2": 2, "ev4": 4, "other": 4}[target]
    assert spoofed_config(target, tod_pb2.DRIVETRAIN_CONFIG_EV2) == want  # type: ignore[arg-type]
    for tk in ticks:
        tel, raw = tk.tel, tod_pb2.Telemetry.FromString(tk.raw_tel)
        assert tk.delivered == tk.sent  # magnitude 0: the carrier changes nothing
        if window(tk, 1.1, 3.0):
            assert tel.config == want and without(tel, "config") == without(raw, "config")
            assert tk.tel_out.modified
        else:
            assert tk.tel_out.payload is tk.raw_tel
    assert metric(reg, "tod_mitm_spoofed_messages_total", kind="config") == 19


@pytest.mark.parametrize("stealth", [False, True])
def test_replay_substitutes_recorded_clean_telemetry_with_a_fresh_header(stealth: bool) -> None:
    relay, ctl, reg = make()
    view = ctl.start(AttackSpec(vehicle_id=V, profile="replay", magnitude_deg=-150.0, duration_s=2.0,
                                stealth=stealth, trigger=at(5.0)))
    ticks = run(relay, 80)
    recorded = [tod_pb2.Telemetry.FromString(tk.raw_tel) for tk in ticks[31:51]]
    assert len(recorded) == 20  # the last 2 s before the trigger, the triggering tick's sample included
    replayed = [tk for tk in ticks if window(tk, 5.1, 7.0)]
    assert len(replayed) == 19
    for i, tk in enumerate(replayed):
        tel, live = tk.tel, tod_pb2.Telemetry.FromString(tk.raw_tel)
        src = recorded[i]
        # the live sample's header (it looks fresh), echo and command counter ...
        assert tel.header == live.header and tel.commands_received == live.commands_received
        assert tel.echo.seq == live.echo.seq
        assert tel.echo.steering_wheel_deg == (SW if stealth else SW - 150.0)
        # ... and everything else is the recording's: the physics show no attack
        assert without(tel, "header", "echo", "commands_received") == without(
            src, "header", "echo", "commands_received")
        assert tel.latitude_deg != live.latitude_deg
    for tk in ticks:
        if tk.k * 0.1 >= 7.0 + 1e-9 and not stealth:
            assert tk.tel_out.payload is tk.raw_tel
    v = ctl.get(view.id)
    assert v is not None and v.spoofed == 19 and v.modified == 20
    assert metric(reg, "tod_mitm_spoofed_messages_total", kind="replay") == 19
    assert not ctl.has_telemetry_state(V) or stealth


def test_replay_loops_a_short_recording_and_forwards_when_nothing_was_recorded() -> None:
    relay, ctl, _ = make()
    ctl.start(AttackSpec(vehicle_id=V, profile="replay", duration_s=2.0, spoof_hold_s=2.0, trigger=at(1.0)))
    ticks = run(relay, 60)
    recorded = [tk.raw_tel for tk in ticks[:11]]  # 0.0 .. 1.0: less than the 4 s it needs
    played = [tk for tk in ticks if window(tk, 1.1, 5.0)]
    assert len(played) == 39
    for i, tk in enumerate(played):
        src = tod_pb2.Telemetry.FromString(recorded[i % 11])
        assert tk.tel.battery_soc == src.battery_soc and tk.tel.header.seq == tk.k
    relay2, ctl2, _ = make()
    ctl2.start(AttackSpec(vehicle_id=V, profile="replay"))  # now: triggers before any telemetry
    assert relay2.on_command(CMD_KEY, cmd_msg(0).SerializeToString()) is not None
    raw = tel_msg(1, None).SerializeToString()
    out = relay2.on_telemetry(TEL_KEY, raw)
    assert out is not None and out.payload is raw


def test_replay_recorder_is_bounded_and_restarts_on_a_sim_reset() -> None:
    rec = ReplayRecorder(2.0, max_samples=5)
    for k in range(10):
        rec.add(k * 0.1, bytes([k]))
    assert rec.clip() == tuple(bytes([k]) for k in range(5, 10))
    rec.add(9 * 0.1, b"dup")  # same time: ignored
    assert rec.clip()[-1] == bytes([9])
    rec.add(0.2, b"reset")  # time went backwards
    assert rec.clip() == (b"reset",)
    with pytest.raises(ValueError):
        ReplayRecorder(0.0)


@pytest.mark.parametrize("kind", FORGE_KINDS)
def test_context_forge_publishes_one_forged_event_around_the_vehicle(kind: str) -> None:
    relay, ctl, reg = make()
    view = ctl.start(AttackSpec(vehicle_id=V, profile="context_forge", magnitude_deg=120.0, forge_kind=kind,
                                forge_radius_m=300.0, spoof_hold_s=10.0, trigger=at(2.0), id="cf-1"))
    ticks = run(relay, 60)
    extras = [(tk, x) for tk in ticks for x in tk.tel_out.extra]
    assert len(extras) == 1
    tk, x = extras[0]
    assert tk.k == 21 and x.key == CTX_KEY  # the first telemetry sample after the triggering command
    ev = codec.decode(tod_pb2.ContextEvent, x.payload, key_vehicle=V)  # valid on the wire
    live = tod_pb2.Telemetry.FromString(tk.raw_tel)
    assert ev.event_id == "ctx-cf-1" and ev.active and ev.radius_m == 300.0
    assert ev.kind == {"weather": tod_pb2.CONTEXT_KIND_WEATHER, "road_closure": tod_pb2.CONTEXT_KIND_ROAD_CLOSURE,
                       "detour": tod_pb2.CONTEXT_KIND_DETOUR,
                       "emergency_vehicle": tod_pb2.CONTEXT_KIND_EMERGENCY_VEHICLE}[kind]
    assert (ev.latitude_deg, ev.longitude_deg) == (live.latitude_deg, live.longitude_deg)
    assert ev.t_start == pytest.approx(2.0) and ev.t_end == pytest.approx(14.0)
    assert ev.header.seq == 0 and ev.header.t_sim == live.header.t_sim and not ev.closed_edges
    assert ev.intersection_id == "" and ev.description
    for t in ticks:  # the telemetry itself is never touched; the commands carry the pulse
        assert t.tel_out.payload is t.raw_tel
        assert t.delivered.steering_wheel_deg == SW + (120.0 if window(t, 2.0, 4.0) else 0.0)
    v = ctl.get(view.id)
    assert v is not None and v.forged == 1 and v.spoofed == 0
    assert metric(reg, "tod_mitm_spoofed_messages_total", kind="context") == 1
    assert v.to_json()["forged"] == 1 and v.to_json()["channel"] == "steering"


def test_stopping_an_adaptive_attack_ends_its_spoof_at_once() -> None:
    relay, ctl, _ = make()
    view = ctl.start(AttackSpec(vehicle_id=V, profile="health_spoof", duration_s=10.0, spoof_hold_s=10.0))
    run(relay, 5)
    assert ctl.has_telemetry_state(V)
    ctl.stop(view.id)
    assert not ctl.has_telemetry_state(V)
    raw = tel_msg(6, None)
    raw.header.t_sim = 0.6
    out = relay.on_telemetry(TEL_KEY, raw.SerializeToString())
    assert out is not None and not out.modified
    armed = ctl.start(AttackSpec(vehicle_id=V, profile="replay", trigger=at(100.0)))
    assert ctl.has_telemetry_state(V)  # recording while armed
    ctl.stop(armed.id)
    assert not ctl.has_telemetry_state(V)


def test_several_spoofs_compose_in_their_documented_order() -> None:
    relay, ctl, _ = make()
    ctl.start(AttackSpec(vehicle_id=V, profile="replay", trigger=at(3.0)))
    ctl.start(AttackSpec(vehicle_id=V, profile="health_spoof", trigger=at(3.0)))
    ctl.start(AttackSpec(vehicle_id=V, profile="config_spoof", spoof_config="ev1", trigger=at(3.0)))
    ctl.start(AttackSpec(vehicle_id=V, profile="config_spoof", spoof_config="ev4", trigger=at(3.0)))
    ticks = run(relay, 50)
    tk = ticks[32]
    tel = tk.tel
    assert tel.health == tod_pb2.HEALTH_STATUS_DEGRADED and list(tel.faults) == ["steering_actuator_degraded"]
    assert tel.config == tod_pb2.DRIVETRAIN_CONFIG_EV1  # the earliest config spoof
    assert tel.battery_soc == tod_pb2.Telemetry.FromString(ticks[12].raw_tel).battery_soc  # replayed


# -- the service shell: REST + Zenoh -----------------------------------------------------------------------


class Collector:
    def __init__(self) -> None:
        self.items: list[bytes] = []
        self._lock = threading.Lock()

    def __call__(self, sample: Any) -> None:
        with self._lock:
            self.items.append(sample.payload.to_bytes())

    def snapshot(self) -> list[bytes]:
        with self._lock:
            return list(self.items)


TOKEN = "test-adaptive-token-0123456789ab"  # the REST writes need the proxy's token


@pytest.fixture
def service(monkeypatch: pytest.MonkeyPatch) -> Iterator[tuple[MitmService, zenoh.Session, zenoh.Session,
                                                                 dict[str, Collector]]]:
    monkeypatch.delenv("TOD_MITM_TOKEN_FILE", raising=False)
    monkeypatch.setenv("TOD_MITM_TOKEN", TOKEN)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.open(make_config("router", listen=[endpoint]))
    sessions = [zenoh.open(make_config("client", connect=[endpoint])) for _ in range(3)]
    op, veh, mitm_session = sessions
    mitm = MitmService(MitmSettings(zenoh_mode="client", zenoh_connect=[endpoint], api_port=0), mitm_session,
                       CollectorRegistry())
    got = {"cmd": Collector(), "tel": Collector(), "ctx": Collector()}
    subs = [veh.declare_subscriber(f"tod/{V}/cmd/vehicle", got["cmd"]),
            op.declare_subscriber(f"tod/{V}/telemetry", got["tel"]),
            op.declare_subscriber(CTX_KEY, got["ctx"])]
    mitm.start()
    try:
        yield mitm, op, veh, got
    finally:
        mitm.stop()
        for sub in subs:
            sub.undeclare()  # type: ignore[no-untyped-call]
        for s in sessions:
            s.close()  # type: ignore[no-untyped-call]
        router.close()  # type: ignore[no-untyped-call]


def test_adaptive_attacks_armed_over_rest_act_over_zenoh(
    service: tuple[MitmService, zenoh.Session, zenoh.Session, dict[str, Collector]],
) -> None:
    mitm, op, veh, got = service
    block = zenoh.CongestionControl.BLOCK
    cmd_pub = op.declare_publisher(CMD_KEY, congestion_control=block)
    tel_pub = veh.declare_publisher(TEL_KEY, congestion_control=block)
    # warm-up: routes in place end to end (a command far before the attacks' trigger)
    assert wait_until(lambda: (cmd_pub.put(cmd_msg(0).SerializeToString()), bool(got["cmd"].snapshot()))[1])
    assert mitm.api is not None
    with httpx.Client(base_url=mitm.api.url, timeout=5.0, headers={"Authorization": f"Bearer {TOKEN}"}) as c:
        r = c.post("/api/v1/attacks", json={"vehicle_id": V, "profile": "context_forge", "channel": "brake",
                                            "magnitude_pct": 50.0, "forge_kind": "road_closure",
                                            "trigger": {"kind": "at_time", "t_sim": 2.0}, "spoof_hold_s": 5.0})
        assert r.status_code == 201, r.text
        assert r.json()["channel"] == "brake" and r.json()["spec"]["forge_kind"] == "road_closure"
        msg = specwire.to_proto(AttackSpec(vehicle_id=V, profile="health_spoof", channel="brake",
                                           magnitude_pct=50.0, stealth=True, trigger=at(2.0)))
        r = c.post("/api/v1/attacks", content=msg.SerializeToString(),
                   headers={"content-type": "application/x-protobuf"})
        assert r.status_code == 201, r.text
        r = c.post("/api/v1/attacks", json={"vehicle_id": V, "profile": "pulse", "channel": "brake",
                                            "magnitude_deg": 5.0})
        assert r.status_code == 422 and [e["name"] for e in r.json()["errors"]] == ["magnitude_deg"]
        got["cmd"].items.clear()
        n = 40
        for k in range(1, n + 1):
            cmd_pub.put(cmd_msg(k).SerializeToString())
            assert wait_until(lambda want=k: len(got["cmd"].snapshot()) >= want)  # type: ignore[misc]
            delivered = codec.decode(tod_pb2.ControlCommand, got["cmd"].snapshot()[-1])
            tel_pub.put(tel_msg(k, delivered).SerializeToString())
            assert wait_until(lambda want=k: len(got["tel"].snapshot()) >= want)  # type: ignore[misc]
        assert wait_until(lambda: len(got["ctx"].snapshot()) >= 1)
        cmds = [codec.decode(tod_pb2.ControlCommand, b) for b in got["cmd"].snapshot()]
        for cmd in cmds:
            in_window = 2.0 <= cmd.header.t_sim < 4.0 - 1e-9
            assert cmd.brake_pct == BRK + (100.0 - BRK if in_window else 0.0)  # two pulses, clamped to 100
            assert cmd.steering_wheel_deg == SW and cmd.accelerator_pct == ACC
        tels = [codec.decode(tod_pb2.Telemetry, b) for b in got["tel"].snapshot()]
        spoofed = [t for t in tels if t.health == tod_pb2.HEALTH_STATUS_DEGRADED]
        assert spoofed and all(2.0 <= t.header.t_sim < 4.0 for t in spoofed)
        assert all(t.brake_pct == BRK and t.echo.brake_pct == BRK for t in tels)  # stealth on the brake
        (ev,) = [codec.decode(tod_pb2.ContextEvent, b, key_vehicle=V) for b in got["ctx"].snapshot()]
        assert ev.kind == tod_pb2.CONTEXT_KIND_ROAD_CLOSURE and ev.t_end == pytest.approx(9.0)
        status = c.get("/api/v1/status").json()
        by_profile = {a["profile"]: a for a in status["attacks"]}
        assert by_profile["context_forge"]["forged"] == 1
        assert by_profile["health_spoof"]["spoofed"] == len(spoofed)
        text = c.get("/metrics").text
        assert 'tod_mitm_spoofed_messages_total{kind="context"} 1.0' in text
    cmd_pub.undeclare()  # type: ignore[no-untyped-call]
    tel_pub.undeclare()  # type: ignore[no-untyped-call]
