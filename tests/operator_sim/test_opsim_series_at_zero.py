"""operator-sim's bounded-label series exist at 0 in a fresh registry (before their first event)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, generate_latest

from tod_operator_sim.service import ERROR_WHERES, REJECT_REASONS, REPLAN_REASONS, Metrics
from tod_proto import codec, keys


def test_a_fresh_registry_exposes_every_reason_and_place_at_zero() -> None:
    reg = CollectorRegistry()
    Metrics(reg)
    lines = generate_latest(reg).decode().splitlines()
    assert {*codec.REASONS, "overflow", "auth"} <= set(REJECT_REASONS)
    assert set(ERROR_WHERES) == {keys.TELEMETRY, keys.CONTEXT} and set(REPLAN_REASONS) == {"closure", "deviation"}
    for reason in REJECT_REASONS:
        assert f'tod_operator_sim_rejected_messages_total{{reason="{reason}"}} 0.0' in lines, reason
    for where in ERROR_WHERES:
        assert f'tod_operator_sim_internal_errors_total{{where="{where}"}} 0.0' in lines, where
    for reason in REPLAN_REASONS:
        assert f'tod_operator_sim_replans_total{{reason="{reason}"}} 0.0' in lines, reason
