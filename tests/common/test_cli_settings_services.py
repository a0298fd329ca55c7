"""Every service's command line is pydantic-settings' own CLI (tod_common.cli_settings), not an argparse mirror:
each settings field is a documented ``--kebab-case`` flag, flags beat ``TOD_<SERVICE>_*`` which beats the defaults,
the historical flag names keep working, and a bad value exits 2 naming the field (never a traceback)."""

from __future__ import annotations

import importlib
import subprocess
import sys
from collections.abc import Callable
from typing import Any

import pytest
from pydantic_settings import BaseSettings

from tod_operator_sim.settings import OperatorSimSettings
from tod_vehicle_sim.settings import VehicleSimSettings

#: (package, env prefix, settings class path, entry point returning the exit status)
SERVICES = [
    ("tod_vehicle_sim", "TOD_VEHICLE_SIM_", "tod_vehicle_sim.settings.VehicleSimSettings", "cli"),
    ("tod_operator_sim", "TOD_OPERATOR_SIM_", "tod_operator_sim.settings.OperatorSimSettings", "cli"),
    ("tod_mitm_proxy", "TOD_MITM_", "tod_mitm_proxy.settings.MitmSettings", "main"),
    ("tod_detector", "TOD_DETECTOR_", "tod_detector.settings.DetectorSettings", "cli"),
]
IDS = [s[0] for s in SERVICES]


def _settings_class(path: str) -> type[BaseSettings]:
    mod, _, name = path.rpartition(".")
    cls: type[BaseSettings] = getattr(importlib.import_module(mod), name)
    assert issubclass(cls, BaseSettings)
    return cls


def _entry(package: str, name: str) -> Callable[[list[str]], int]:
    fn = getattr(importlib.import_module(f"{package}.__main__"), name)
    assert callable(fn)
    return fn  # type: ignore[no-any-return]


def _parse(package: str, argv: list[str]) -> Any:
    return importlib.import_module(f"{package}.__main__").parse_settings(argv)


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch: pytest.MonkeyPatch) -> None:
    import os

    for var in [v for v in os.environ if v.startswith("TOD_")]:
        monkeypatch.delenv(var)


@pytest.mark.parametrize(("package", "prefix", "cls", "entry"), SERVICES, ids=IDS)
def test_help_lists_every_field_as_a_documented_flag(package: str, prefix: str, cls: str, entry: str,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    assert _entry(package, entry)(["--help"]) == 0
    out = capsys.readouterr().out
    settings = _settings_class(cls)
    for name, field in settings.model_fields.items():
        flag = "--" + name.replace("_", "-")
        assert flag in out, f"{package}: {flag} missing from --help"
        if field.description:  # documented from the field itself
            first_words = " ".join(field.description.split()[:2])
            assert first_words in " ".join(out.split()), f"{package}: {flag} lacks its description"
        if field.annotation in (bool, bool | None):
            assert "--no-" + name.replace("_", "-") in out, f"{package}: {flag} has no --no- form"
    for common in ("zenoh_connect", "time_scale", "log_level", "metrics_port"):
        assert settings.model_fields[common].description, f"{common} has no description for --help"


@pytest.mark.parametrize(("package", "prefix", "cls", "entry"), SERVICES, ids=IDS)
def test_flags_beat_the_environment_which_beats_the_defaults(package: str, prefix: str, cls: str, entry: str,
                                                              monkeypatch: pytest.MonkeyPatch) -> None:
    default = _parse(package, [])
    assert default.time_scale == 1.0 and default.zenoh_connect == ["tcp/127.0.0.1:7447"]
    monkeypatch.setenv(f"{prefix}TIME_SCALE", "5")
    monkeypatch.setenv(f"{prefix}LOG_LEVEL", "DEBUG")
    monkeypatch.setenv(f"{prefix}ZENOH_CONNECT", '["tcp/env:1"]')
    s = _parse(package, ["--time-scale", "2.5"])
    assert (s.time_scale, s.log_level, s.zenoh_connect) == (2.5, "DEBUG", ["tcp/env:1"])
    s = _parse(package, ["--connect", "tcp/a:1", "--zenoh-connect", "tcp/b:2"])  # the short name and the field's
    assert (s.time_scale, s.zenoh_connect) == (5.0, ["tcp/a:1", "tcp/b:2"])


@pytest.mark.parametrize(("package", "prefix", "cls", "entry"), SERVICES, ids=IDS)
@pytest.mark.parametrize(("argv", "field"), [
    (["--time-scale", "0"], "time_scale"),
    (["--metrics-port", "70000"], "metrics_port"),
    (["--zenoh-mode", "router"], "zenoh_mode"),
    (["--time-scale", "fast"], "time_scale"),
])
def test_a_bad_value_exits_2_naming_the_field(package: str, prefix: str, cls: str, entry: str, argv: list[str],
                                              field: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert _entry(package, entry)(argv) == 2
    err = capsys.readouterr().err
    assert field in err and "Traceback" not in err, err


@pytest.mark.parametrize(("package", "prefix", "cls", "entry"), SERVICES, ids=IDS)
def test_an_unknown_flag_exits_2(package: str, prefix: str, cls: str, entry: str,
                                 capsys: pytest.CaptureFixture[str]) -> None:
    assert _entry(package, entry)(["--no-such-flag", "1"]) == 2
    assert "--no-such-flag" in capsys.readouterr().err


def test_vehicle_sim_keeps_its_flag_names(monkeypatch: pytest.MonkeyPatch) -> None:
    # what tod demo, the compose file and the e2e tests pass
    s = _parse("tod_vehicle_sim", ["--connect", "tcp/127.0.0.1:7000", "--time-scale", "4", "--vehicle", "van-1:ev4",
                                   "--vehicle", "van-2:ev2:adverse", "--plant", "spread", "--fleet", "3",
                                   "--metrics-port", "9101", "--metrics-addr", "0.0.0.0", "--zenoh-mode", "client",
                                   "--seed", "7", "--command-timeout-s", "0.8", "--telemetry-direct",
                                   "--keys-file", "/nonexistent/k.json", "--no-require-auth"])
    assert isinstance(s, VehicleSimSettings)
    assert s.vehicles == ["van-1:ev4", "van-2:ev2:adverse"] and (s.plant, s.fleet_size, s.seed) == ("spread", 3, 7)
    assert (s.metrics_port, s.metrics_addr, s.command_timeout_s, s.telemetry_direct) == (9101, "0.0.0.0", 0.8, True)
    assert [v for v, _c, _p in s.fleet()] == ["van-1", "van-2", "fleet-0001", "fleet-0002", "fleet-0003"]
    assert (str(s.keys_file), s.require_auth, s.time_scale) == ("/nonexistent/k.json", False, 4.0)
    monkeypatch.setenv("TOD_VEHICLE_SIM_TELEMETRY_DIRECT", "true")
    assert _parse("tod_vehicle_sim", []).telemetry_direct is True
    assert _parse("tod_vehicle_sim", ["--no-telemetry-direct"]).telemetry_direct is False  # the flag wins
    assert _parse("tod_vehicle_sim", ["--vehicles", "a:ev1", "--fleet-size", "2"]).fleet_size == 2


def test_operator_sim_keeps_its_flag_names(monkeypatch: pytest.MonkeyPatch) -> None:
    s = _parse("tod_operator_sim", ["--connect", "tcp/127.0.0.1:7000", "--mission", "van-1=/tmp/m-van-1.geojson",
                                    "--mission", "van-2=seed:3", "--driver-seed", "van-1=4", "--driver-seed",
                                    "van-2=0", "--driver-profile", "drawn", "--fleet", "2", "--metrics-port", "9102"])
    assert isinstance(s, OperatorSimSettings)
    assert s.missions == ["van-1=/tmp/m-van-1.geojson", "van-2=seed:3"] and s.driver_seeds == ["van-1=4", "van-2=0"]
    assert (s.driver_profile, s.fleet_size, s.metrics_port) == ("drawn", 2, 9102)
    assert s.mission_sources()["fleet-0002"] == "seed:1002" and s.driver_seed("van-1") == 4
    monkeypatch.setenv("TOD_OPERATOR_SIM_MISSIONS", '["van-9=seed:9"]')
    assert _parse("tod_operator_sim", []).missions == ["van-9=seed:9"]
    assert _parse("tod_operator_sim", ["--mission", "van-1=seed:1"]).missions == ["van-1=seed:1"]  # the flag wins
    # an item holding a comma goes as a JSON list (the lazy form splits on commas)
    assert _parse("tod_operator_sim", ["--mission", '["van-1=/tmp/a,b.geojson"]']).missions == [
        "van-1=/tmp/a,b.geojson"]


@pytest.mark.parametrize(("package", "argv", "field"), [
    ("tod_vehicle_sim", ["--vehicle", "van-1:ev9"], "vehicles"),
    ("tod_vehicle_sim", ["--plant", "icy"], "plant"),
    ("tod_vehicle_sim", ["--fleet", "-1"], "fleet_size"),
    ("tod_vehicle_sim", ["--command-timeout-s", "0"], "command_timeout_s"),
    ("tod_operator_sim", ["--mission", "van-1"], "missions"),
    ("tod_operator_sim", ["--mission", 'van-1=/tmp/"x".geojson'], "missions"),  # a value the CLI cannot decode
    ("tod_operator_sim", ["--driver-seed", "van-1=x"], "driver_seeds"),
    ("tod_operator_sim", ["--driver-profile", "reckless"], "driver_profile"),
])
def test_simulator_specific_bad_values_exit_2_naming_the_field(package: str, argv: list[str], field: str,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    assert _entry(package, "cli")(argv) == 2
    err = capsys.readouterr().err
    assert field in err and "Traceback" not in err, err


@pytest.mark.e2e
@pytest.mark.parametrize("package", ["tod_vehicle_sim", "tod_operator_sim"])
def test_the_process_exits_2_without_a_traceback(package: str) -> None:
    proc = subprocess.run([sys.executable, "-m", package, "--time-scale", "-1"], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert "time_scale" in proc.stderr and "Traceback" not in proc.stderr
