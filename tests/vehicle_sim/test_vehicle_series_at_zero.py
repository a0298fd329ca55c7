"""vehicle-sim's bounded-label series exist at 0 in a fresh registry (before their first event), so that
rate()/increase() and the alerting rules see the first rejection or error as a step from 0."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, generate_latest

from tod_proto import codec, keys
from tod_vehicle_sim.service import ERROR_WHERES, REJECT_REASONS, Metrics


def test_a_fresh_registry_exposes_every_reason_and_place_at_zero() -> None:
    reg = CollectorRegistry()
    Metrics(reg)
    lines = generate_latest(reg).decode().splitlines()
    assert {*codec.REASONS, "overflow", "auth"} <= set(REJECT_REASONS)
    assert {"tick", "mission_query", keys.CMD_VEHICLE, keys.MISSION} <= set(ERROR_WHERES)
    for reason in REJECT_REASONS:
        assert f'tod_vehicle_sim_rejected_messages_total{{reason="{reason}"}} 0.0' in lines, reason
    for where in ERROR_WHERES:
        assert f'tod_vehicle_sim_internal_errors_total{{where="{where}"}} 0.0' in lines, where
