"""``tod attack ...`` against a real uvicorn server; the relay bench as a smoke run."""

from __future__ import annotations

import json
import logging
from collections.abc import Iterator
from pathlib import Path

import pytest
from google.protobuf import json_format
from prometheus_client import CollectorRegistry

from tod_common.tokens import TokenConfig, WriteAuth
from tod_common.zenoh_io import free_port
from tod_mitm_proxy import specwire
from tod_mitm_proxy.api import ApiServer, create_app
from tod_mitm_proxy.attacks import AttackSpec, Trigger
from tod_mitm_proxy.bench import main as bench_main
from tod_mitm_proxy.bench import percentile
from tod_mitm_proxy.cli import attack_main
from tod_mitm_proxy.relay import AttackController, RelayMetrics

TOKEN = "test-cli-token-0123456789abcdef"


@pytest.fixture
def mitm(monkeypatch: pytest.MonkeyPatch) -> Iterator[tuple[str, AttackController]]:
    reg = CollectorRegistry()
    ctl = AttackController()
    RelayMetrics(reg, ctl, logging.getLogger("test.mitm.cli"))
    monkeypatch.delenv("TOD_MITM_TOKEN_FILE", raising=False)
    monkeypatch.setenv("TOD_MITM_TOKEN", TOKEN)  # what `tod attack` sends
    server = ApiServer(create_app(ctl, reg, auth=WriteAuth("mitm", TokenConfig(TOKEN.encode()), reg)), "127.0.0.1", 0)
    server.start()
    try:
        yield server.url, ctl
    finally:
        server.stop()


def test_start_list_status_stop(mitm: tuple[str, AttackController], capsys: pytest.CaptureFixture[str]) -> None:
    url, ctl = mitm
    rc = attack_main(
        [
            "--url",
            url,
            "start",
            "--vehicle",
            "van-1",
            "--profile",
            "pulse",
            "--magnitude",
            "90",
            "--trigger",
            "mid_turn",
        ]
    )
    assert rc == 0
    assert capsys.readouterr().out.startswith("atk-1 armed")
    view = ctl.get("atk-1")
    assert view is not None and view.spec.trigger.kind == "mid_turn" and view.spec.magnitude_deg == 90.0

    rc = attack_main(
        [
            "--url",
            url,
            "--json",
            "start",
            "--vehicle",
            "van-2",
            "--profile",
            "custom",
            "--waveform",
            "0:0,1:50,2:0",
        ]
    )
    assert rc == 0
    assert json.loads(capsys.readouterr().out)["spec"]["waveform"] == [[0.0, 0.0], [1.0, 50.0], [2.0, 0.0]]

    assert attack_main(["--url", url, "list"]) == 0
    out = capsys.readouterr().out
    assert "atk-1" in out and "atk-2" in out and "vehicle_id" in out
    assert attack_main(["--url", url, "status"]) == 0
    assert "forwarded=0 modified=0" in capsys.readouterr().out

    assert attack_main(["--url", url, "stop", "atk-1"]) == 0
    assert "atk-1 stopped" in capsys.readouterr().out
    assert attack_main(["--url", url, "stop", "atk-404"]) == 1
    assert "404" in capsys.readouterr().err
    assert attack_main(["--url", url, "stop", "--all"]) == 0
    assert "stopped 1 attack(s)" in capsys.readouterr().out


def test_spec_file_and_overrides(
    mitm: tuple[str, AttackController], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    url, ctl = mitm
    f = tmp_path / "atk.json"
    f.write_text(json.dumps({"vehicle_id": "van-1", "profile": "sine", "magnitude_deg": 20, "period_s": 1.0}))
    assert attack_main(["--url", url, "start", "--spec", str(f), "--stealth", "--id", "mine"]) == 0
    view = ctl.get("mine")
    assert view is not None and view.spec.stealth and view.spec.period_s == 1.0
    assert attack_main(["--url", url, "start", "--spec", str(f), "--id", "rel", "--direction", "oppose"]) == 0
    view = ctl.get("rel")
    assert view is not None and view.spec.direction == "oppose"


def test_invalid_spec_checked_locally(mitm: tuple[str, AttackController], capsys: pytest.CaptureFixture[str]) -> None:
    url, ctl = mitm
    assert attack_main(["--url", url, "start", "--vehicle", "../x", "--profile", "pulse"]) == 2
    assert "vehicle_id" in capsys.readouterr().err
    assert attack_main(["--url", url, "start", "--vehicle", "v", "--profile", "pulse", "--trigger", "at_time"]) == 2
    assert "trigger.t_sim" in capsys.readouterr().err
    assert attack_main(["--url", url, "start", "--vehicle", "v", "--profile", "custom", "--waveform", "nope"]) == 2
    assert attack_main(["--url", url, "stop"]) == 2
    assert attack_main(["--url", url, "stop", "../status"]) == 2
    assert attack_main(["--url", url, "bogus"]) == 2
    assert ctl.list() == []


def test_unreachable(capsys: pytest.CaptureFixture[str]) -> None:
    url = f"http://127.0.0.1:{free_port()}"
    assert attack_main(["--url", url, "--timeout", "1", "list"]) == 3
    assert "cannot reach" in capsys.readouterr().err


def test_percentile() -> None:
    assert percentile([1.0, 2.0, 3.0, 4.0, 5.0], 50) == 3.0
    assert percentile([1.0, 2.0], 50) == 1.5
    assert percentile([7.0], 99) == 7.0


def test_bench_smoke_in_process(capsys: pytest.CaptureFixture[str]) -> None:
    assert bench_main(["-n", "40", "--rate", "400", "--rounds", "2", "--in-process"]) == 0
    out = capsys.readouterr().out
    for name in ("direct", "relay idle", "relay attacking", "added by relay idle"):
        assert name in out


def test_spec_file_in_the_proto_forms(mitm: tuple[str, AttackController], tmp_path: Path) -> None:
    url, ctl = mitm
    spec = AttackSpec(vehicle_id="van-3", profile="bias", magnitude_deg=15.0,
                      trigger=Trigger(kind="at_time", t_sim=0.0))
    msg = specwire.to_proto(spec)
    f = tmp_path / "atk.json"
    f.write_text(json_format.MessageToJson(msg))
    assert attack_main(["--url", url, "start", "--spec", str(f), "--id", "camel"]) == 0
    view = ctl.get("camel")
    assert view is not None and view.spec == spec.with_id("camel")
    b = tmp_path / "atk.pb"
    b.write_bytes(msg.SerializeToString())
    assert attack_main(["--url", url, "start", "--spec", str(b), "--id", "bin", "--magnitude", "-5"]) == 0
    view = ctl.get("bin")
    assert view is not None and view.spec.magnitude_deg == -5.0 and view.spec.trigger.kind == "at_time"
    b.write_bytes(b"\xff\xfe garbage")
    assert attack_main(["--url", url, "start", "--spec", str(b)]) == 2
