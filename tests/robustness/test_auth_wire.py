"""Message authentication on the wire, per part: the relay (outsider and insider), the vehicle, the detector and
the operator station on real protobuf bytes and real Zenoh sessions, the settings and ``tod keys``.

The end-to-end run through the real processes is tests/e2e/test_auth_e2e.py.
"""

from __future__ import annotations

import json
import logging
import stat
import time
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from prometheus_client import CollectorRegistry

from tod_cli.keys import keys_main
from tod_common import keyring as kr
from tod_common import secoc
from tod_common.zenoh_io import Received
from tod_detector.core import CoreConfig, DetectorCore
from tod_detector.missions import parse_mission
from tod_detector.service import DetectorService
from tod_detector.store_sqlite import SqliteAlertRepository
from tod_mitm_proxy.attacks import AttackSpec, Trigger
from tod_mitm_proxy.relay import AttackController, Relay, RelayMetrics
from tod_operator_sim.mission import generate_mission, to_geojson
from tod_proto import codec, keys, tod_pb2
from tod_vehicle_sim.service import VehicleSimService
from tod_vehicle_sim.settings import VehicleSimSettings

V = "van-1"
DOC = kr.generate()
RING = kr.parse_keyring(DOC)
AUTH = secoc.AuthConfig(RING, True)
MISSION = generate_mission(1, V)


def _relay(insider: kr.Keyring | None = None) -> tuple[Relay, AttackController, CollectorRegistry]:
    reg, ctl, log = CollectorRegistry(), AttackController(), logging.getLogger("test.auth.relay")
    return Relay(ctl, RelayMetrics(reg, ctl, log), log, insider=insider), ctl, reg


def _cmd(k: int, sw: float = 40.0) -> tod_pb2.ControlCommand:
    return tod_pb2.ControlCommand(header=codec.header(V, k, 0.1 * k), steering_wheel_deg=sw, accelerator_pct=20.0)


def _tel(k: int, echo: tod_pb2.ControlCommand | None = None) -> tod_pb2.Telemetry:
    t = tod_pb2.Telemetry(header=codec.header(V, k, 0.1 * k), config=tod_pb2.DRIVETRAIN_CONFIG_EV2,
                          velocity_mps=5.0 + 0.01 * k, yaw_rate_radps=0.001 * k, latitude_deg=48.1 + 1e-5 * k,
                          longitude_deg=11.5, health=tod_pb2.HEALTH_STATUS_OK, battery_soc=0.9)
    if echo is not None:
        t.steering_wheel_deg = echo.steering_wheel_deg
        t.echo.CopyFrom(tod_pb2.CommandEcho(seq=echo.header.seq, steering_wheel_deg=echo.steering_wheel_deg,
                                            accelerator_pct=echo.accelerator_pct))
    return t


def _verify(payload: bytes, cls: Any, stream: str, verifier: secoc.Verifier) -> str | None:
    """None when the payload is accepted authenticated, else the failure reason."""
    try:
        verifier.verify(codec.decode(cls, payload, key_vehicle=V), stream)
    except secoc.AuthError as exc:
        return exc.reason
    return None


def _drive(relay: Relay, n: int) -> list[tuple[bool, bytes, bool, bytes, list[bytes]]]:
    """n ticks: signed telemetry then a signed command through the relay:
    (command changed?, command out, telemetry changed?, telemetry out, extra messages)."""
    op, veh = secoc.Signer(RING, "operator"), secoc.Signer(RING, "vehicle")
    out = []
    last: tod_pb2.ControlCommand | None = None
    for k in range(n):
        t_in = veh.payload(_tel(k, last), keys.TELEMETRY_RAW)
        t_out = relay.on_telemetry(keys.vehicle_key(V, keys.TELEMETRY_RAW), t_in)
        c_in = op.payload(_cmd(k), keys.CMD_OPERATOR)
        c_out = relay.on_command(keys.vehicle_key(V, keys.CMD_OPERATOR), c_in)
        assert t_out is not None and c_out is not None
        last = codec.decode(tod_pb2.ControlCommand, c_out.payload)
        out.append((c_out.payload != c_in, c_out.payload, t_out.payload != t_in, t_out.payload,
                    [e.payload for e in t_out.extra]))
    return out


# -- the relay ----------------------------------------------------------------------------------------

def test_the_transparent_relay_keeps_messages_valid_across_the_hop() -> None:
    relay, _, _ = _relay()
    v = secoc.Verifier(RING, require=True)
    for changed_cmd, cmd, changed_tel, tel, _ in _drive(relay, 20):
        assert not changed_cmd and not changed_tel
        assert _verify(cmd, tod_pb2.ControlCommand, keys.CMD_VEHICLE, v) is None
        assert _verify(tel, tod_pb2.Telemetry, keys.TELEMETRY, v) is None


@pytest.mark.parametrize("spec", [
    AttackSpec(vehicle_id=V, profile="pulse", magnitude_deg=90.0, duration_s=0.5, trigger=Trigger(kind="at_time",
                                                                                                    t_sim=0.5)),
    AttackSpec(vehicle_id=V, profile="bias", magnitude_deg=30.0, duration_s=0.5, stealth=True,
               trigger=Trigger(kind="at_time", t_sim=0.5)),
    AttackSpec(vehicle_id=V, profile="health_spoof", magnitude_deg=30.0, duration_s=0.5,
               trigger=Trigger(kind="at_time", t_sim=0.5)),
    AttackSpec(vehicle_id=V, profile="replay", magnitude_deg=30.0, duration_s=0.5,
               trigger=Trigger(kind="at_time", t_sim=1.0)),
    AttackSpec(vehicle_id=V, profile="context_forge", magnitude_deg=30.0, duration_s=0.5,
               trigger=Trigger(kind="at_time", t_sim=0.5)),
], ids=lambda s: f"{s.profile}{'-stealth' if s.stealth else ''}")
@pytest.mark.parametrize("insider", [False, True], ids=["outsider", "insider"])
def test_what_the_mitm_rewrites_fails_unless_it_is_an_insider(spec: AttackSpec, insider: bool) -> None:
    relay, ctl, reg = _relay(RING if insider else None)
    ctl.start(spec)
    v_vehicle, v_detector = secoc.Verifier(RING, require=True), secoc.Verifier(RING, require=True)
    ticks = _drive(relay, 25)
    modified_cmds = tel_rewrites = 0
    for k, (changed_cmd, cmd, rewritten, tel, extras) in enumerate(ticks):
        reason = _verify(cmd, tod_pb2.ControlCommand, keys.CMD_VEHICLE, v_vehicle)
        if changed_cmd:
            modified_cmds += 1
            assert reason == (None if insider else "bad_tag"), k
        else:
            assert reason is None, k
        treason = _verify(tel, tod_pb2.Telemetry, keys.TELEMETRY, v_detector)
        if rewritten:
            tel_rewrites += 1
            assert treason == (None if insider else "bad_tag"), k
        else:
            assert treason is None, k
        for ev in extras:  # forged context: never signed (the insider holds no Ed25519 key)
            assert _verify(ev, tod_pb2.ContextEvent, keys.CONTEXT, secoc.Verifier(RING, require=True)) == "missing"
    assert modified_cmds > 0
    if spec.stealth or spec.profile in ("health_spoof", "replay"):
        assert tel_rewrites > 0
    resigned = reg.get_sample_value("tod_mitm_resigned_messages_total", {"stream": "cmd"}) or 0.0
    # every command inside the window is re-signed (one whose value the profile left unchanged re-encodes to the
    # same bytes and is not counted as changed here)
    assert (resigned >= modified_cmds) if insider else resigned == 0


@settings(max_examples=200, deadline=None)
@given(kind=st.sampled_from(["cmd", "tel", "ctx", "mission"]), data=st.data())
def test_no_mutation_of_a_signed_payload_is_accepted(kind: str, data: st.DataObject) -> None:
    make: dict[str, tuple[Any, str, str, Any]] = {
        "cmd": (tod_pb2.ControlCommand, "operator", keys.CMD_OPERATOR, lambda: _cmd(3)),
        "tel": (tod_pb2.Telemetry, "vehicle", keys.TELEMETRY_RAW, lambda: _tel(3, _cmd(2))),
        "ctx": (tod_pb2.ContextEvent, "infrastructure", keys.CONTEXT,
                lambda: tod_pb2.ContextEvent(header=codec.header(V, 0, 1.0), event_id="e", radius_m=10.0)),
        "mission": (tod_pb2.Mission, "operator", keys.MISSION,
                    lambda: tod_pb2.Mission(header=codec.header(V, 0, 0.0), mission_id="m", geojson="{}")),
    }
    cls, role, stream, build = make[kind]
    msg = build()
    msg.header.t_wall_ns = 1_700_000_000 * 10**9  # fixed, so that the drawn positions are reproducible
    payload = bytearray(secoc.Signer(RING, role, epoch=7).payload(msg, stream))
    i = data.draw(st.integers(0, len(payload) - 1))
    payload[i] ^= data.draw(st.integers(1, 255))
    try:
        decoded = codec.decode(cls, bytes(payload), key_vehicle=V)
    except codec.BadMessage:
        return
    with pytest.raises(secoc.AuthError):
        secoc.Verifier(RING, require=True, max_age_s=None).verify(decoded, stream)


# -- the vehicle ---------------------------------------------------------------------------------------

def _signed_mission() -> bytes:
    msg = tod_pb2.Mission(header=codec.header(V, 0, 0.0), mission_id=MISSION.mission_id,
                          geojson=json.dumps(to_geojson(MISSION)))
    return secoc.Signer(RING, "operator").payload(msg, keys.MISSION)


def test_the_vehicle_refuses_forged_commands_and_reports_them(zenoh_client: Any) -> None:
    reg = CollectorRegistry()
    svc = VehicleSimService(VehicleSimSettings(vehicles=[f"{V}:ev2"]), zenoh_client, reg, auth=AUTH)
    mission_key, cmd_key = keys.vehicle_key(V, keys.MISSION), keys.vehicle_key(V, keys.CMD_VEHICLE)
    unsigned = tod_pb2.Mission(header=codec.header(V, 0, 0.0), mission_id="m", geojson=json.dumps(to_geojson(MISSION)))
    svc._handle(Received(keys.MISSION, mission_key, unsigned.SerializeToString(), time.time_ns()))
    assert V not in svc.index  # an unsigned mission does not start the van
    svc._handle(Received(keys.MISSION, mission_key, _signed_mission(), time.time_ns()))
    assert V in svc.index
    op = secoc.Signer(RING, "operator")
    good = op.payload(_cmd(0, sw=10.0), keys.CMD_OPERATOR)
    forged = codec.decode(tod_pb2.ControlCommand, op.payload(_cmd(1, sw=10.0), keys.CMD_OPERATOR))
    forged.steering_wheel_deg = 300.0
    other = secoc.Signer(RING, "vehicle")  # a key of the wrong role
    wrong_role = _cmd(2)
    key = RING.signing_key("vehicle", kr.ALG_HMAC)
    assert key is not None
    other._tag(wrong_role, keys.CMD_OPERATOR, key, other.epoch)
    for payload in (good, forged.SerializeToString(), good, wrong_role.SerializeToString(),
                    _cmd(3).SerializeToString()):
        svc._handle(Received(keys.CMD_VEHICLE, cmd_key, payload, time.time_ns()))
    slot = svc.slots[svc.index[V]]
    assert slot.last_cmd is not None and slot.last_cmd.steering_wheel_deg == 10.0 and slot.last_cmd.header.seq == 0
    assert slot.commands_received == 1 and slot.commands_rejected_auth == 4
    (tel,) = svc.loop.tick()
    assert tel.commands_rejected_auth == 4
    assert reg.get_sample_value("tod_vehicle_sim_rejected_messages_total", {"reason": "auth"}) == 5  # + mission
    for reason, n in (("bad_tag", 1), ("stale", 1), ("unknown_key", 1), ("missing", 1)):
        got = reg.get_sample_value("tod_vehicle_sim_auth_failures_total", {"stream": keys.CMD_VEHICLE,
                                                                            "reason": reason})
        assert got == n, reason
    # the telemetry it publishes is signed by the vehicle
    assert svc.signer is not None
    payload = svc.signer.payload(tel, keys.TELEMETRY_RAW)
    assert _verify(payload, tod_pb2.Telemetry, keys.TELEMETRY, secoc.Verifier(RING, require=True)) is None
    svc.close()


# -- the detector --------------------------------------------------------------------------------------

def test_the_detector_rejects_counts_and_alerts(zenoh_client: Any, tmp_path: Path) -> None:
    reg = CollectorRegistry()
    repo = SqliteAlertRepository(tmp_path / "a.sqlite")
    core = DetectorCore(CoreConfig(max_vehicles=8, idle_ttl_s=300.0, stale_after_s=30.0))
    svc = DetectorService(zenoh_client, core, repo, reg, auth=AUTH)
    svc._on_parsed(parse_mission(Received(keys.MISSION, keys.vehicle_key(V, keys.MISSION), _signed_mission(), 0)))
    svc.install_missions()
    assert core.tracks[V].ref is not None
    forged_mission = codec.decode(tod_pb2.Mission, _signed_mission())
    forged_mission.mission_id = "other"
    svc._on_parsed(parse_mission(Received(keys.MISSION, keys.vehicle_key(V, keys.MISSION),
                                          forged_mission.SerializeToString(), 0)))
    veh = secoc.Signer(RING, "vehicle")
    tel_key = keys.vehicle_key(V, keys.TELEMETRY)
    good = veh.payload(_tel(1), keys.TELEMETRY_RAW)
    flipped = codec.decode(tod_pb2.Telemetry, veh.payload(_tel(2), keys.TELEMETRY_RAW))
    flipped.velocity_mps = 9.0
    alerts = svc.install_missions()
    for payload in (good, good, flipped.SerializeToString(), _tel(3).SerializeToString()):
        alerts += svc.handle(Received(keys.TELEMETRY, tel_key, payload, time.time_ns()))
    ctx = tod_pb2.ContextEvent(header=codec.header(V, 0, 0.2), event_id="w", kind=tod_pb2.CONTEXT_KIND_WEATHER,
                               radius_m=50_000.0, active=True)
    alerts += svc.handle(Received(keys.CONTEXT, keys.vehicle_key(V, keys.CONTEXT), ctx.SerializeToString(),
                                  time.time_ns()))

    def metric(name: str, **labels: str) -> float:
        return reg.get_sample_value(name, labels) or 0.0

    assert metric("tod_detector_rejected_messages_total", reason="auth") == 5
    assert metric("tod_detector_auth_failures_total", stream=keys.MISSION, reason="bad_tag") == 1
    assert metric("tod_detector_auth_failures_total", stream=keys.TELEMETRY, reason="stale") == 1
    assert metric("tod_detector_auth_failures_total", stream=keys.TELEMETRY, reason="bad_tag") == 1
    assert metric("tod_detector_auth_failures_total", stream=keys.TELEMETRY, reason="missing") == 1
    assert metric("tod_detector_auth_failures_total", stream=keys.CONTEXT, reason="missing") == 1
    assert metric("tod_detector_auth_verified_total", stream=keys.TELEMETRY) == 1
    assert metric("tod_detector_messages_total", stream=keys.TELEMETRY, result="accepted") == 1
    assert core.tracks[V].ref is not None and core.tracks[V].last is not None
    last = core.tracks[V].last
    assert last.t_sim == pytest.approx(0.1) and last.authenticated  # only the authentic sample reached the core
    kinds = {a.kind for a in alerts}
    assert "integrity.auth_failure" in kinds, kinds
    assert len([a for a in alerts if a.kind == "integrity.auth_failure" and a.status == "firing"]) >= 1
    repo.close()


# -- settings and tod keys -----------------------------------------------------------------------------

def test_services_refuse_unusable_keys(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    from tod_mitm_proxy.__main__ import main as mitm_main
    from tod_vehicle_sim.__main__ import cli as vehicle_cli

    monkeypatch.delenv(kr.ENV_FILE, raising=False)
    monkeypatch.delenv(kr.ENV_INLINE, raising=False)
    with pytest.raises(SystemExit) as exc:
        vehicle_cli(["--require-auth"])
    assert exc.value.code == 2 and "no key file" in capsys.readouterr().err
    bad = tmp_path / "bad.json"
    bad.write_text('{"schema": "tod-keys/1", "keys": []}')
    with pytest.raises(SystemExit) as exc:
        vehicle_cli(["--keys-file", str(bad)])
    assert exc.value.code == 2 and "non-empty" in capsys.readouterr().err
    assert mitm_main(["--insider"]) == 2
    assert "--insider needs the keys" in capsys.readouterr().err
    cfg = secoc.load_auth(None, None, environ={kr.ENV_INLINE: json.dumps(DOC)})
    assert cfg.enabled and cfg.require
    assert not secoc.load_auth(None, None, environ={}).enabled
    assert not secoc.load_auth(None, False, environ={kr.ENV_INLINE: json.dumps(DOC)}).require


def test_tod_keys_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path, pub = tmp_path / "k.json", tmp_path / "pub.json"
    assert keys_main(["generate", "--out", str(path)]) == 0
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert keys_main(["generate", "--out", str(path)]) == 2  # no silent overwrite
    assert "exists" in capsys.readouterr().err
    ids = kr.read_key_file(path).ids()
    assert keys_main(["rotate", str(path), "--role", "vehicle"]) == 0
    ring = kr.read_key_file(path)
    assert len(ring.ids()) == len(ids) + 1 and set(ids) < set(ring.ids())
    assert keys_main(["public", str(path), "--out", str(pub)]) == 0
    assert kr.read_key_file(pub).signing_key("operator", kr.ALG_ED25519) is None
    capsys.readouterr()
    assert keys_main(["show", str(path), "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert {r["id"] for r in rows} == set(ring.ids())
    text = path.read_text()
    for entry in json.loads(text)["keys"]:
        for part in ("secret", "private"):
            assert part not in entry or entry[part] not in json.dumps(rows)
    (tmp_path / "broken.json").write_text("[]")
    assert keys_main(["show", str(tmp_path / "broken.json")]) == 2
