"""Settings from env and flags, the start-up attacks file, and the Zenoh control handler (pure part)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from google.protobuf import json_format
from pydantic import ValidationError

from tod_mitm_proxy.__main__ import main, parse_settings
from tod_mitm_proxy.attacks import AttackSpec, Trigger
from tod_mitm_proxy.relay import AttackController
from tod_mitm_proxy.service import ControlHandler, load_attacks_file
from tod_mitm_proxy.specwire import SpecError, to_proto
from tod_proto import tod_pb2


def test_env_then_flags(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TOD_MITM_API_PORT", "9100")
    monkeypatch.setenv("TOD_MITM_MAX_VEHICLES", "7")
    s = parse_settings(["--connect", "tcp/127.0.0.1:7000"])
    assert (s.api_port, s.max_vehicles, s.zenoh_connect) == (9100, 7, ["tcp/127.0.0.1:7000"])
    s = parse_settings(["--api-port", "0", "--zenoh-connect", "tcp/a:1", "--connect", "tcp/b:2", "--insider",
                        "--no-require-auth", "--inbox-size", "64"])  # every field is a flag, lists repeat
    assert (s.api_port, s.zenoh_connect, s.insider, s.require_auth, s.inbox_size) == (
        0, ["tcp/a:1", "tcp/b:2"], True, False, 64)
    with pytest.raises(ValidationError):
        parse_settings(["--api-port", "70000"])
    with pytest.raises(SystemExit) as refused:
        parse_settings(["--no-such-flag"])
    assert refused.value.code == 2


def test_attacks_file(tmp_path: Path) -> None:
    f = tmp_path / "a.json"
    f.write_text(json.dumps({"attacks": [{"vehicle_id": "v", "profile": "pulse", "magnitude_deg": 5}]}))
    assert [s.profile for s in load_attacks_file(f)] == ["pulse"]
    f.write_text(json.dumps([{"vehicle_id": "v", "profile": "pulse"}, {"vehicle_id": "v/1", "profile": "pulse"}]))
    with pytest.raises(SpecError, match=r"attacks\.1\.vehicle_id"):
        load_attacks_file(f)
    # the proto3 JSON mapping and the binary AttackList are attacks files too
    specs = [AttackSpec(vehicle_id="v", profile="sine", magnitude_deg=3.0, period_s=2.0),
             AttackSpec(vehicle_id="w", profile="pulse", trigger=Trigger(kind="at_time", t_sim=0.0))]
    lst = tod_pb2.AttackList(attacks=[to_proto(s) for s in specs])
    f.write_text(json_format.MessageToJson(lst))
    assert load_attacks_file(f) == specs
    f.write_bytes(lst.SerializeToString())
    assert load_attacks_file(f) == specs
    f.write_bytes(b"\xff\x00 neither")
    with pytest.raises(SpecError, match="AttackList"):
        load_attacks_file(f)


def test_control_handler_operations() -> None:
    h = ControlHandler(AttackController())
    ok, body = h.handle("tod/mitm/attacks/start", b'{"vehicle_id": "v", "profile": "ramp", "magnitude_deg": 40}')
    assert ok and body["id"] == "atk-1"
    ok, body = h.handle("tod/mitm/attacks/start", b"{not json")
    assert not ok and body["status"] == 422
    ok, body = h.handle("tod/mitm/attacks/start", None)
    assert not ok and body["status"] == 422
    ok, body = h.handle("tod/mitm/attacks/start", b"x" * (300 * 1024))
    assert not ok and body["status"] == 413
    ok, body = h.handle("tod/mitm/attacks/stop", None, "id=atk-1")
    assert ok and body["stopped"][0]["state"] == "stopped"
    ok, body = h.handle("tod/mitm/status", None)
    assert ok and body["attacks"][0]["id"] == "atk-1"
    ok, body = h.handle("tod/mitm/whatever", None)
    assert not ok and body["status"] == 404


def test_bad_attacks_file_exits_2_naming_the_field(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "a.json"
    f.write_text(json.dumps([{"vehicleId": "v", "profile": "pulse", "durationS": -1}]))
    assert main(["--attacks-file", str(f), "--api-port", "0"]) == 2
    assert "attacks.0.duration_s" in capsys.readouterr().err
