"""Bearer tokens on the REST writes of the MITM and the detector, against real uvicorn servers.

No token -> 401 with ``WWW-Authenticate: Bearer``; a malformed header -> 401; a wrong
token -> 403; the right one -> the write happens. Refusals are problem+json, counted in
``tod_<service>_http_auth_failures_total{reason}``, decided before the body is read, and
neither the presented nor the configured token ever shows in a response or a log line.
Without a configured token every write is refused; the explicit insecure opt-out opens
them and says so in a gauge. ``tod attack`` sends the token from the environment or a file.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest
from prometheus_client import CollectorRegistry

from tod_common.tokens import TokenConfig, TokenConfigError, WriteAuth, check, token_config
from tod_detector.api import create_app as detector_app
from tod_detector.server import ApiServer as DetectorServer
from tod_detector.store_sqlite import SqliteAlertRepository
from tod_detector.views import NoVehicles
from tod_mitm_proxy.api import MAX_BODY_BYTES, ApiServer, create_app
from tod_mitm_proxy.cli import attack_main
from tod_mitm_proxy.relay import AttackController, RelayMetrics

TOKEN = "Zq3-right-token_of.the~mitm+0123456789/AB="
WRONG = "Zq3-wrong-token_of.the~mitm+0123456789/AB="
SPEC = {"vehicle_id": "van-1", "profile": "pulse", "magnitude_deg": 90.0, "duration_s": 2.0}


def bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def failures(registry: CollectorRegistry, service: str, reason: str) -> float:
    return registry.get_sample_value(f"tod_{service}_http_auth_failures_total", {"reason": reason}) or 0.0


@dataclass
class Mitm:
    url: str
    controller: AttackController
    registry: CollectorRegistry


def serve_mitm(auth_config: TokenConfig | None, environ: dict[str, str] | None = None) -> tuple[ApiServer, Mitm]:
    reg = CollectorRegistry()
    ctl = AttackController()
    RelayMetrics(reg, ctl, logging.getLogger("test.tokens.mitm"))
    auth = None if auth_config is None else WriteAuth("mitm", auth_config, reg)
    if auth is None and environ is not None:
        auth = WriteAuth.from_env("mitm", reg, environ)
    server = ApiServer(create_app(ctl, reg, auth=auth), "127.0.0.1", 0)
    server.start()
    return server, Mitm(server.url, ctl, reg)


@pytest.fixture
def mitm() -> Iterator[Mitm]:
    server, m = serve_mitm(TokenConfig(TOKEN.encode(), source="test"))
    try:
        yield m
    finally:
        server.stop()


@pytest.fixture(autouse=True)
def _all_logs(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.DEBUG)


def assert_no_token_leaked(caplog: pytest.LogCaptureFixture, *texts: str) -> None:
    for secret in (TOKEN, WRONG):
        assert secret not in caplog.text, "a token appears in the logs"
        for t in texts:
            assert secret not in t, "a token appears in a response"


# -- the MITM ---------------------------------------------------------------------------------------------


def test_mitm_writes_need_the_right_token(mitm: Mitm, caplog: pytest.LogCaptureFixture) -> None:
    seen: list[str] = []
    with httpx.Client(base_url=mitm.url, timeout=5.0) as c:
        r = c.post("/api/v1/attacks", json=SPEC)
        seen.append(r.text + str(r.headers))
        assert r.status_code == 401 and r.headers["content-type"] == "application/problem+json"
        assert r.headers["www-authenticate"].startswith("Bearer ")
        assert r.json() == {"type": "about:blank", "title": "Unauthorized", "status": 401, "detail": r.json()["detail"]}
        for header in (f"Basic {TOKEN}".encode(), b"Bearer", f"Bearer {TOKEN} extra".encode(),
                       f"Bearer  {TOKEN}".encode(), "Bearer ä".encode()):
            r = c.post("/api/v1/attacks", json=SPEC, headers={"Authorization": header})  # type: ignore[dict-item]
            seen.append(r.text + str(r.headers))
            if header.startswith(b"Bearer  "):  # surrounding whitespace is not a different token
                assert r.status_code == 201, r.text
                continue
            assert r.status_code == 401 and 'error="invalid_request"' in r.headers["www-authenticate"], header
        two = httpx.Headers([("Authorization", f"Bearer {TOKEN}"), ("Authorization", f"Bearer {WRONG}")])
        r = c.post("/api/v1/attacks", json=SPEC, headers=two)
        assert r.status_code == 401  # two credentials: malformed, whichever is right
        r = c.post("/api/v1/attacks", json=SPEC, headers=bearer(WRONG))
        seen.append(r.text + str(r.headers))
        assert r.status_code == 403 and r.json()["status"] == 403 and r.json()["title"] == "Forbidden"
        assert r.headers["content-type"] == "application/problem+json"
        assert len(mitm.controller.list()) == 1  # only the whitespace variant of the right token armed one

        r = c.post("/api/v1/attacks", json=SPEC, headers=bearer(TOKEN))
        assert r.status_code == 201, r.text
        atk = r.json()["id"]
        for path in (f"/api/v1/attacks/{atk}", "/api/v1/attacks"):
            assert c.delete(path).status_code == 401
            assert c.delete(path, headers=bearer(WRONG)).status_code == 403
        assert mitm.controller.get(atk) is not None and mitm.controller.get(atk).state == "armed"  # type: ignore[union-attr]
        assert c.delete(f"/api/v1/attacks/{atk}", headers=bearer(TOKEN)).status_code == 200
        assert c.delete("/api/v1/attacks", headers=bearer(TOKEN)).status_code == 200
        # reads stay open
        for path in ("/api/v1/attacks", "/api/v1/status", "/healthz", "/metrics", "/openapi.json"):
            assert c.get(path).status_code == 200, path
        # unknown methods and paths are writes too: refused before routing
        assert c.request("PATCH", "/api/v1/attacks").status_code == 401
        assert c.post("/nowhere").status_code == 401
        assert c.post("/nowhere", headers=bearer(TOKEN)).status_code == 404
        metrics = c.get("/metrics").text
    assert failures(mitm.registry, "mitm", "missing") == 5.0  # post, 2 deletes, patch, /nowhere
    assert failures(mitm.registry, "mitm", "malformed") == 5.0  # 4 malformed single headers + two headers
    assert failures(mitm.registry, "mitm", "wrong") == 3.0
    assert 'tod_mitm_http_auth_failures_total{reason="wrong"} 3.0' in metrics
    assert "tod_mitm_http_auth_required 1.0" in metrics
    assert_no_token_leaked(caplog, *seen, metrics)
    assert "rejected input: missing POST /api/v1/attacks from 127.0.0.1" in caplog.text  # logged, throttled


def test_mitm_refuses_an_anonymous_body_before_reading_it(mitm: Mitm) -> None:
    with httpx.Client(base_url=mitm.url, timeout=10.0) as c:
        huge = b"x" * (MAX_BODY_BYTES * 2)
        r = c.post("/api/v1/attacks", content=huge, headers={"content-type": "application/json"})
        assert r.status_code == 401  # not 413: the guard answers before the body limit reads anything
        r = c.post("/api/v1/attacks", content=huge, headers={"content-type": "application/json", **bearer(TOKEN)})
        assert r.status_code == 413
    assert mitm.controller.list() == []


def test_mitm_documents_bearer_auth_on_its_writes(mitm: Mitm) -> None:
    doc = httpx.get(f"{mitm.url}/openapi.json", timeout=5.0).json()
    schemes = doc["components"]["securitySchemes"]
    assert [s["scheme"] for s in schemes.values()] == ["bearer"]
    post = doc["paths"]["/api/v1/attacks"]["post"]
    assert post["security"] and {"401", "403"} <= set(post["responses"])
    assert doc["paths"]["/api/v1/attacks/{attack_id}"]["delete"]["security"]
    assert "security" not in doc["paths"]["/api/v1/attacks"]["get"]


def test_without_a_configured_token_every_write_is_refused(caplog: pytest.LogCaptureFixture) -> None:
    server, m = serve_mitm(None, environ={})
    try:
        with httpx.Client(base_url=m.url, timeout=5.0) as c:
            for headers in ({}, bearer(TOKEN)):
                r = c.post("/api/v1/attacks", json=SPEC, headers=headers)
                assert r.status_code == 403 and "without a token" in r.json()["detail"]
            assert c.get("/api/v1/attacks").status_code == 200
    finally:
        server.stop()
    assert failures(m.registry, "mitm", "not_configured") == 2.0
    assert m.controller.list() == []
    assert "every REST write is refused" in caplog.text


def test_the_insecure_opt_out_opens_writes_and_says_so(caplog: pytest.LogCaptureFixture) -> None:
    server, m = serve_mitm(None, environ={"TOD_MITM_INSECURE_NO_TOKEN": "1"})
    try:
        with httpx.Client(base_url=m.url, timeout=5.0) as c:
            assert c.post("/api/v1/attacks", json=SPEC).status_code == 201
            assert "tod_mitm_http_auth_required 0.0" in c.get("/metrics").text
    finally:
        server.stop()
    assert "OPEN to anyone" in caplog.text


def test_the_token_file_of_the_environment_is_what_the_app_uses(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    secret = tmp_path / "mitm-token"
    secret.write_text(TOKEN + "\n")
    os.chmod(secret, 0o600)
    monkeypatch.delenv("TOD_MITM_TOKEN", raising=False)
    monkeypatch.delenv("TOD_MITM_INSECURE_NO_TOKEN", raising=False)
    monkeypatch.setenv("TOD_MITM_TOKEN_FILE", str(secret))
    reg = CollectorRegistry()
    ctl = AttackController()
    server = ApiServer(create_app(ctl, reg), "127.0.0.1", 0)  # the service's own path: from the environment
    server.start()
    try:
        with httpx.Client(base_url=server.url, timeout=5.0) as c:
            assert c.post("/api/v1/attacks", json=SPEC).status_code == 401
            assert c.post("/api/v1/attacks", json=SPEC, headers=bearer(TOKEN)).status_code == 201
    finally:
        server.stop()


def test_token_configuration_errors_name_the_variable_never_the_token(tmp_path: Path) -> None:
    with pytest.raises(TokenConfigError, match="not both"):
        token_config("mitm", {"TOD_MITM_TOKEN": TOKEN, "TOD_MITM_TOKEN_FILE": str(tmp_path / "t")})
    with pytest.raises(TokenConfigError, match="cannot read"):
        token_config("mitm", {"TOD_MITM_TOKEN_FILE": str(tmp_path / "missing")})
    for weak in ("short", "has spaces in it 0123456789", "x" * 5000):
        with pytest.raises(TokenConfigError) as exc:
            token_config("detector", {"TOD_DETECTOR_TOKEN": weak})
        assert weak not in str(exc.value) and "TOD_DETECTOR_TOKEN" in str(exc.value)
    with pytest.raises(TokenConfigError, match="contradict"):
        token_config("mitm", {"TOD_MITM_TOKEN": TOKEN, "TOD_MITM_INSECURE_NO_TOKEN": "yes"})
    with pytest.raises(TokenConfigError):
        token_config("mitm", {"TOD_MITM_INSECURE_NO_TOKEN": "maybe"})
    assert TOKEN not in repr(token_config("mitm", {"TOD_MITM_TOKEN": TOKEN}))
    # an empty variable is unset: a launcher clears an inherited file variable by setting it empty
    assert token_config("mitm", {"TOD_MITM_TOKEN": TOKEN, "TOD_MITM_TOKEN_FILE": ""}).token == TOKEN.encode()
    cfg = TokenConfig(TOKEN.encode())
    assert check(cfg, [f"bearer {TOKEN}".encode()]) is None  # the scheme is case-insensitive (RFC 7235)
    assert check(cfg, [f"Bearer {TOKEN[:-1]}".encode()]) == "wrong"


# -- the detector ---------------------------------------------------------------------------------------


def test_detector_writes_need_the_right_token(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    reg = CollectorRegistry()
    repo = SqliteAlertRepository(tmp_path / "alerts.sqlite")
    app = detector_app(repo=repo, vehicles=NoVehicles(), readiness=dict, registry=reg,
                       auth=WriteAuth("detector", TokenConfig(TOKEN.encode()), reg))
    seen = []
    try:
        with DetectorServer(app) as server, httpx.Client(base_url=server.url, timeout=5.0) as c:
            for method in ("POST", "PUT", "PATCH", "DELETE"):
                r = c.request(method, "/api/v1/alerts")
                seen.append(r.text)
                assert r.status_code == 401 and r.headers["www-authenticate"].startswith("Bearer"), method
                assert r.headers["content-type"] == "application/problem+json"
                r = c.request(method, "/api/v1/alerts", headers=bearer(WRONG))
                seen.append(r.text)
                assert r.status_code == 403 and r.json()["status"] == 403, method
                # the right token passes the guard: /api/v1/alerts itself takes no write, so routing says 405
                r = c.request(method, "/api/v1/alerts", headers=bearer(TOKEN))
                assert r.status_code == 405 and r.headers["allow"] == "GET", method
            assert c.get("/api/v1/alerts").status_code == 200  # reads stay open
            metrics = c.get("/metrics").text
    finally:
        repo.close()
    assert failures(reg, "detector", "missing") == 4.0 and failures(reg, "detector", "wrong") == 4.0
    assert 'tod_detector_http_requests_total{method="POST",route="unmatched",status="401"} 1.0' in metrics
    assert_no_token_leaked(caplog, *seen, metrics)


# -- tod attack sends the token --------------------------------------------------------------------------


def test_tod_attack_sends_the_token_from_env_or_file(
    mitm: Mitm, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str],
    caplog: pytest.LogCaptureFixture,
) -> None:
    for var in ("TOD_MITM_TOKEN", "TOD_MITM_TOKEN_FILE"):
        monkeypatch.delenv(var, raising=False)
    start = ["--url", mitm.url, "start", "--vehicle", "van-1", "--profile", "pulse", "--magnitude", "90"]
    assert attack_main(start) == 1
    err = capsys.readouterr().err
    assert "HTTP 401" in err and "TOD_MITM_TOKEN" in err
    assert attack_main(["--url", mitm.url, "list"]) == 0  # reads need none
    monkeypatch.setenv("TOD_MITM_TOKEN", WRONG)
    assert attack_main(start) == 1 and "HTTP 403" in capsys.readouterr().err
    monkeypatch.setenv("TOD_MITM_TOKEN", TOKEN)
    assert attack_main(start) == 0
    monkeypatch.delenv("TOD_MITM_TOKEN")
    f = tmp_path / "token"
    f.write_text(TOKEN + "\n")
    assert attack_main(["--token-file", str(f), *start]) == 0
    assert attack_main(["--token-file", str(f), "--url", mitm.url, "stop", "--all"]) == 0
    assert attack_main(["--token-file", str(tmp_path / "missing"), *start]) == 2
    out = capsys.readouterr()
    assert len(mitm.controller.list()) == 2
    assert_no_token_leaked(caplog, out.out, out.err)


@pytest.mark.parametrize(("module", "var"),
                         [("tod_detector", "TOD_DETECTOR_TOKEN"), ("tod_mitm_proxy", "TOD_MITM_TOKEN")])
def test_a_service_with_an_unusable_token_configuration_exits_2_naming_the_variable(module: str, var: str) -> None:
    env = {**os.environ, var: "short", f"{var}_FILE": ""}
    proc = subprocess.run([sys.executable, "-m", module], env=env, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert var in proc.stderr and "Traceback" not in proc.stderr and "short" not in proc.stderr
