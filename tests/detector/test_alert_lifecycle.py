"""The alert lifecycle over REST: acknowledge, resolve, comment, silences, audited with the token's principal.

A real uvicorn server over a real SQLite file; the principals come from a real token file of
``name:token`` lines, read the way the service reads it (:func:`tod_common.tokens.token_config`).
The store-level rules (both stores) are in test_store_contract.py.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import httpx
import pytest
from prometheus_client import CollectorRegistry

from tod_common.tokens import DEFAULT_PRINCIPAL, TokenConfig, TokenConfigError, WriteAuth, parse_tokens, token_config
from tod_detector.api import MAX_BODY_BYTES, create_app
from tod_detector.model import AlertKind, AlertStatus, NewAlert, Severity, fingerprint
from tod_detector.server import ApiServer
from tod_detector.store_sqlite import SqliteAlertRepository
from tod_detector.views import NoVehicles

ALICE = "alice-token-0123456789abcdefghij"
BOB = "bob-token-0123456789abcdefghijkl"
T0 = datetime(2026, 5, 1, 12, 0, tzinfo=UTC)


@dataclass
class Api:
    client: httpx.Client
    repo: SqliteAlertRepository
    ids: list[str]
    path: Path


def alert(n: int, vehicle_id: str = "van-1", kind: AlertKind = AlertKind.ROUTE_WRONG_MANEUVER,
          status: AlertStatus = AlertStatus.FIRING) -> NewAlert:
    return NewAlert(fingerprint=fingerprint(vehicle_id, kind, n), vehicle_id=vehicle_id, kind=kind,
                    severity=Severity.CRITICAL, status=status, starts_at_sim=float(n), starts_at=T0,
                    intersection_id=f"i{n}", summary=f"{vehicle_id} #{n}")


@pytest.fixture
def api(tmp_path: Path) -> Iterator[Api]:
    tokens = tmp_path / "tokens"
    tokens.write_text(f"# operators of the SOC\nalice:{ALICE}\n\nbob: {BOB}\n")
    registry = CollectorRegistry()
    auth = WriteAuth("detector", token_config("detector", {"TOD_DETECTOR_TOKEN_FILE": str(tokens)}), registry)
    repo = SqliteAlertRepository(tmp_path / "alerts.db")
    app = create_app(repo=repo, vehicles=NoVehicles(), readiness=dict, registry=registry, auth=auth)
    try:
        with ApiServer(app) as server, httpx.Client(base_url=server.url, timeout=10.0) as client:
            ids = [repo.upsert(alert(n))[0].id for n in range(3)]
            ids.append(repo.upsert(alert(9, vehicle_id="van-2", kind=AlertKind.INTEGRITY_STREAM_GAP))[0].id)
            yield Api(client, repo, ids, tmp_path)
    finally:
        repo.close()


def as_(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def test_ack_comment_resolve_record_the_principal_of_the_token(api: Api) -> None:
    aid = api.ids[0]
    r = api.client.post(f"/api/v1/alerts/{aid}/ack", json={"comment": "on it", "actor": "mallory"},
                        headers=as_(ALICE))
    assert r.status_code == 422 and r.json()["errors"][0]["name"] == "actor"  # no free-text actor is taken
    r = api.client.post(f"/api/v1/alerts/{aid}/ack", json={"comment": "on it"}, headers=as_(ALICE))
    assert r.status_code == 200, r.text
    assert r.json()["lifecycle"]["state"] == "acknowledged"
    r = api.client.post(f"/api/v1/alerts/{aid}/comments", json={"text": "GPS looks fine"}, headers=as_(BOB))
    assert r.status_code == 201
    r = api.client.post(f"/api/v1/alerts/{aid}/resolve", headers=as_(ALICE))
    assert r.status_code == 200
    body = api.client.get(f"/api/v1/alerts/{aid}").json()
    assert body["lifecycle"]["state"] == "resolved" and body["lifecycle"]["silenced_by"] == []
    assert [(e["actor"], e["action"], e["text"]) for e in body["lifecycle"]["audit"]] == [
        ("alice", "ack", "on it"), ("bob", "comment", "GPS looks fine"), ("alice", "resolve", None)]
    assert all(datetime.fromisoformat(e["at"]).tzinfo is not None for e in body["lifecycle"]["audit"])
    again = api.client.post(f"/api/v1/alerts/{aid}/resolve", json={}, headers=as_(BOB))
    assert again.status_code == 200 and again.json()["lifecycle"] == body["lifecycle"]  # idempotent
    r = api.client.post(f"/api/v1/alerts/{aid}/ack", headers=as_(BOB))
    assert r.status_code == 409 and r.headers["content-type"] == "application/problem+json"
    page = api.client.get("/api/v1/alerts", params={"lifecycle": "resolved"}).json()
    assert [a["id"] for a in page["items"]] == [aid]


def test_an_acknowledgement_survives_the_detector_raising_the_same_alert(api: Api) -> None:
    aid = api.ids[1]
    assert api.client.post(f"/api/v1/alerts/{aid}/ack", headers=as_(ALICE)).status_code == 200
    merged, created = api.repo.upsert(alert(1))
    assert not created and merged.id == aid and merged.occurrences == 2
    body = api.client.get(f"/api/v1/alerts/{aid}").json()
    assert body["lifecycle"]["state"] == "acknowledged" and body["occurrences"] == 2


def test_writes_need_a_token_and_bad_requests_are_problems(api: Api) -> None:
    aid = api.ids[0]
    assert api.client.post(f"/api/v1/alerts/{aid}/ack").status_code == 401
    assert api.client.post(f"/api/v1/alerts/{aid}/ack", headers=as_("x" * 32)).status_code == 403
    assert api.client.post("/api/v1/silences", json={}).status_code == 401
    r = api.client.post("/api/v1/alerts/alr-00000000000000000000000000/ack", headers=as_(ALICE))
    assert r.status_code == 404 and r.json()["status"] == 404
    for bad in ({"text": ""}, {"text": "x" * 2001}, {}, {"text": 3}):
        r = api.client.post(f"/api/v1/alerts/{aid}/comments", json=bad, headers=as_(ALICE))
        assert r.status_code == 422 and r.json()["errors"][0]["name"] == "text", bad
    r = api.client.post(f"/api/v1/alerts/{aid}/comments", content=b"{not json", headers={
        **as_(ALICE), "Content-Type": "application/json"})
    assert r.status_code == 422 and r.json()["errors"] == [{"name": "body", "reason": "not valid JSON"}]
    assert api.repo.get(aid).lifecycle.audit == []  # type: ignore[union-attr]  # nothing refused was written


def test_silences_over_rest(api: Api) -> None:
    ends = (datetime.now(UTC) + timedelta(hours=1)).isoformat()
    spec = {"matchers": [{"name": "vehicle_id", "value": "van-1"},
                         {"name": "intersection_id", "value": "i[01]", "isRegex": True}],
            "endsAt": ends, "comment": "road works on i0 and i1"}
    r = api.client.post("/api/v1/silences", json=spec, headers=as_(BOB))
    assert r.status_code == 201, r.text
    s = r.json()
    assert s["createdBy"] == "bob" and s["status"] == {"state": "active"} and s["id"].startswith("sil-")
    assert set(s) == {"id", "matchers", "startsAt", "endsAt", "createdBy", "comment", "updatedAt", "status"}
    assert s["matchers"][0] == {"name": "vehicle_id", "value": "van-1", "isRegex": False, "isEqual": True}
    shown = {a["id"]: a["lifecycle"] for a in api.client.get("/api/v1/alerts").json()["items"]}
    assert len(shown) == 4  # silenced alerts are still stored and shown
    assert [aid for aid, lc in shown.items() if lc["silenced_by"] == [s["id"]]] == api.ids[1::-1]
    audit = shown[api.ids[0]]["audit"]
    assert [(e["actor"], e["action"]) for e in audit] == [("bob", "silenced")]
    assert api.client.get("/api/v1/silences").json()["items"] == [s]
    assert api.client.get(f"/api/v1/silences/{s['id']}").json() == s
    r = api.client.delete(f"/api/v1/silences/{s['id']}", headers=as_(ALICE))
    assert r.status_code == 200 and r.json()["status"] == {"state": "expired"}
    lc = api.client.get(f"/api/v1/alerts/{api.ids[0]}").json()["lifecycle"]
    assert lc["silenced_by"] == [] and (lc["audit"][-1]["actor"], lc["audit"][-1]["action"]) == ("alice", "unsilenced")
    assert api.client.delete("/api/v1/silences/sil-00000000000000000000000000", headers=as_(ALICE)).status_code == 404
    assert api.client.get("/api/v1/silences/nope").status_code == 422


@pytest.mark.parametrize(("change", "name"), [
    ({"matchers": []}, "matchers"),
    ({"matchers": [{"name": "driver", "value": "x"}]}, "matchers.0.name"),
    ({"matchers": [{"name": "kind", "value": "(a+)+", "isRegex": True}]}, "matchers.0"),
    ({"matchers": [{"name": "kind", "value": "a*b*c*d*", "isRegex": True}]}, "matchers.0"),
    ({"matchers": [{"name": "kind", "value": "[", "isRegex": True}]}, "matchers.0"),
    ({"endsAt": "2001-01-01T00:00:00Z"}, "endsAt"),
    ({"startsAt": "2100-01-01T00:00:00Z"}, "endsAt"),
    ({"comment": ""}, "comment"),
    ({"createdBy": "mallory"}, "createdBy"),
])
def test_bad_silences_are_422_naming_the_field(api: Api, change: dict[str, Any], name: str) -> None:
    spec = {"matchers": [{"name": "kind", "value": "route.off_route"}],
            "endsAt": (datetime.now(UTC) + timedelta(hours=1)).isoformat(), "comment": "x", **change}
    r = api.client.post("/api/v1/silences", json=spec, headers=as_(ALICE))
    assert r.status_code == 422 and r.headers["content-type"] == "application/problem+json"
    assert name in [e["name"] for e in r.json()["errors"]], r.json()
    assert api.client.get("/api/v1/silences").json()["items"] == []


def test_the_token_file_names_principals() -> None:
    cfg = parse_tokens(f"alice:{ALICE}\nbob:{BOB}\n".encode(), "test")
    assert [n for n, _ in cfg.entries] == ["alice", "bob"]
    assert parse_tokens(ALICE.encode(), "test").entries == ((DEFAULT_PRINCIPAL, ALICE.encode()),)
    for bad, why in ((f"alice:{ALICE}\nalice:{BOB}", "unique"), (f"alice:{ALICE}\nbob:{ALICE}", "unique"),
                     (f"{ALICE}\n{BOB}", "name each"), (f"alice:{ALICE}\n{BOB}", "name:token"),
                     (f"al ice:{ALICE}", "principal name"), ("alice:short", "characters")):
        with pytest.raises(TokenConfigError, match=why) as err:
            parse_tokens(bad.encode(), "TOD_DETECTOR_TOKEN_FILE (x)")
        assert ALICE not in str(err.value) and BOB not in str(err.value)
    with pytest.raises(TokenConfigError):
        TokenConfig(None, True, "x", (("alice", ALICE.encode()),))  # tokens and the insecure opt-out


def test_a_body_over_the_limit_is_a_413_after_the_token(api: Api) -> None:
    huge = {"text": "x" * (MAX_BODY_BYTES + 1)}
    r = api.client.post(f"/api/v1/alerts/{api.ids[0]}/comments", json=huge, headers=as_(ALICE))
    assert r.status_code == 413 and r.headers["content-type"] == "application/problem+json"
    assert api.client.post(f"/api/v1/alerts/{api.ids[0]}/comments", json=huge).status_code == 401  # token first
    assert api.repo.get(api.ids[0]).lifecycle.audit == []  # type: ignore[union-attr]
