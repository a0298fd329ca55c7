"""The MITM's bounded-label series exist at 0 in a fresh registry (before their first event), and the REST
write refusals too (tod_common.tokens.WriteAuth)."""

from __future__ import annotations

from typing import Any

from prometheus_client import CollectorRegistry, generate_latest

from tod_common.tokens import REASONS as AUTH_REASONS
from tod_common.tokens import TokenConfig, WriteAuth
from tod_mitm_proxy.api import create_app
from tod_mitm_proxy.service import ERROR_WHERES, REJECT_REASONS, MitmService
from tod_mitm_proxy.settings import MitmSettings
from tod_proto import codec


def test_a_fresh_registry_exposes_every_reason_and_place_at_zero(zenoh_endpoint: str, zenoh_client: Any) -> None:
    reg = CollectorRegistry()
    mitm = MitmService(MitmSettings(zenoh_connect=[zenoh_endpoint]), zenoh_client, reg, serve_api=False)
    create_app(mitm.controller, reg, mitm.readiness, errors=mitm.metrics.errors,
               auth=WriteAuth("mitm", TokenConfig(token=b"test-mitm-token-0123456789abcdef", source="test"), reg))
    lines = generate_latest(reg).decode().splitlines()
    assert {*codec.REASONS, "overflow"} <= set(REJECT_REASONS)
    assert {"command", "telemetry", "control", "api", "readiness"} <= set(ERROR_WHERES)
    for reason in REJECT_REASONS:
        assert f'tod_mitm_rejected_messages_total{{reason="{reason}"}} 0.0' in lines, reason
    for where in ERROR_WHERES:
        assert f'tod_mitm_internal_errors_total{{where="{where}"}} 0.0' in lines, where
    for reason in AUTH_REASONS:
        assert f'tod_mitm_http_auth_failures_total{{reason="{reason}"}} 0.0' in lines, reason
