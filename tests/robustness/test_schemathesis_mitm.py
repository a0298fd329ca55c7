"""schemathesis against the MITM's own OpenAPI schema, served by a real uvicorn over a real AttackController.

Every operation gets schemathesis's example, coverage and fuzzing phases, positive
and negative inputs (JSON and binary ``application/x-protobuf`` bodies), derandomized
and bounded. Every built-in check runs: no server error, status code / content type
/ headers / body conform to the schema, invalid input is rejected, valid input
accepted. The exclusions from "valid input accepted", for what the schema cannot
state: the cross-field rules of an AttackSpec (``period_s`` only and always for
``sine``, ``t_sim`` for ``at_time``, a strictly increasing waveform, ...) may reject a
schema-valid JSON body with a 422 whose errors are all such ``value_error``s, and a
binary body (any bytes are a schema-valid ``format: binary`` string) is a 422 unless
it is a valid ``tod.v1.AttackSpec``.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import httpx
import pytest
import schemathesis
from prometheus_client import CollectorRegistry
from schemathesis.checks import positive_data_acceptance

from tod_common.tokens import TokenConfig, WriteAuth
from tod_mitm_proxy.api import ApiServer, create_app
from tod_mitm_proxy.relay import AttackController, RelayMetrics

TOKEN = "test-schemathesis-token-012345678"  # sent with every case; `ignored_auth` checks the writes without it
MAX_EXAMPLES = 100  # per operation, fuzzing phase (the examples and coverage phases add their own)


@schemathesis.serializer("application/x-protobuf")
def _protobuf(_ctx: Any, value: Any) -> bytes:
    """Binary bodies as generated (a ``format: binary`` string): whatever bytes schemathesis makes."""
    if isinstance(value, bytes):
        return value
    return str(value).encode()


@dataclass
class Mitm:
    url: str
    controller: AttackController
    registry: CollectorRegistry


@pytest.fixture(scope="module")
def mitm() -> Iterator[Mitm]:
    registry = CollectorRegistry()
    controller = AttackController(max_live=8, max_history=16)
    metrics = RelayMetrics(registry, controller, logging.getLogger("test.schemathesis.mitm"))
    app = create_app(controller, registry, lambda: {"started": True, "zenoh": True}, errors=metrics.errors,
                     auth=WriteAuth("mitm", TokenConfig(TOKEN.encode()), registry))
    server = ApiServer(app, "127.0.0.1", 0)
    server.start()
    try:
        yield Mitm(server.url, controller, registry)
    finally:
        server.stop()


OPENAPI = create_app(AttackController(), CollectorRegistry()).openapi()
schema = schemathesis.openapi.from_dict(OPENAPI)
schema.config.generation.update(max_examples=MAX_EXAMPLES, deterministic=True, database="none")


def test_the_served_schema_is_the_one_tested(mitm: Mitm) -> None:
    served = httpx.get(f"{mitm.url}/openapi.json", timeout=10.0).json()
    assert served == OPENAPI
    body = OPENAPI["paths"]["/api/v1/attacks"]["post"]["requestBody"]["content"]
    assert set(body) == {"application/json", "application/x-protobuf"}


def _unstateable_422(case: Any, response: Any) -> bool:
    if response.status_code != 422:
        return False
    if (case.media_type or "").startswith("application/x-protobuf"):
        return True
    errors = response.json().get("errors") or []
    return bool(errors) and all(e.get("reason", "").startswith("Value error") for e in errors)


@schema.parametrize()
def test_mitm_api_conforms_and_never_fails(case: Any, mitm: Mitm) -> None:
    response = case.call(base_url=mitm.url, headers={"Authorization": f"Bearer {TOKEN}"})
    excluded = [positive_data_acceptance] if _unstateable_422(case, response) else []
    case.validate_response(response, excluded_checks=excluded)
    if len(mitm.controller.list()) >= 20:  # keep arming possible: stop what the fuzzer armed
        mitm.controller.stop_all()


def test_no_internal_error_was_counted(mitm: Mitm) -> None:
    for where in ("api", "readiness"):
        assert mitm.registry.get_sample_value("tod_mitm_internal_errors_total", {"where": where}) in (None, 0.0)
