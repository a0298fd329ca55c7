"""``/api/v1/alerts``: list, one alert, its lifecycle (ack, resolve, comments) and the live stream."""

from __future__ import annotations

from collections.abc import AsyncIterator, Callable
from datetime import UTC, datetime
from typing import Annotated

from fastapi import APIRouter, Depends, Header, Path, Query, Response
from fastapi.sse import EventSourceResponse, ServerSentEvent
from pydantic import BaseModel, ConfigDict, Field

from tod_common.problems import ProblemError, responses, unprocessable
from tod_detector import lifecycle
from tod_detector.api.deps import Repo, StreamsDep, Writer, admitted
from tod_detector.api.params import ALERT_ID_PATTERN, BAD_CURSOR, IsoDateTime, json_body
from tod_detector.model import Alert, AlertKind, AlertStatus, LifecycleState, Severity
from tod_detector.repository import CURSOR_PATTERN, MAX_PAGE, AlertQuery, exact_ns
from tod_detector.streams import parse_last_event_id
from tod_detector.views import VEHICLE_ID_PATTERN, AlertPage

router = APIRouter(prefix="/api/v1/alerts", tags=["alerts"])
AlertId = Annotated[str, Path(pattern=ALERT_ID_PATTERN)]
_WRITE = responses(401, 403, 404, 409, 413, 422)


class _Body(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class LifecycleNote(_Body):
    comment: str | None = Field(default=None, min_length=1, max_length=lifecycle.MAX_TEXT_CHARS)


class NewComment(_Body):
    text: str = Field(min_length=1, max_length=lifecycle.MAX_TEXT_CHARS)


@router.get(
    "",
    summary="List alerts",
    description="Newest first. Filters combine with AND; `since`/`until` bound `starts_at` "
    "(`since` inclusive, `until` exclusive; ISO-8601 date and time, naive means UTC; `until` before "
    "`since` is a 422). Stored times lie in 1970-01-01..2200-01-01 UTC (an alert's time outside is "
    "stored as the nearest bound); bounds outside that range are answered exactly against them. "
    "`lifecycle` filters on the operator's state (open, acknowledged, resolved). "
    "Follow `next_cursor` for older alerts: pages stay stable while new alerts arrive and old ones "
    "are pruned by the retention policy.",
    response_model=AlertPage,
    responses=responses(422),
)
def list_alerts(
    repo: Repo,
    vehicle_id: Annotated[str | None, Query(pattern=VEHICLE_ID_PATTERN, description="A vehicle id")] = None,
    kind: Annotated[AlertKind | None, Query(description="Alert kind")] = None,
    severity: Annotated[Severity | None, Query()] = None,
    status: Annotated[AlertStatus | None, Query()] = None,
    since: Annotated[IsoDateTime | None, Query(description="starts_at >= since")] = None,
    until: Annotated[IsoDateTime | None, Query(description="starts_at < until")] = None,
    cursor: Annotated[
        str | None,
        Query(pattern=CURSOR_PATTERN, description="`next_cursor` of the previous page (opaque)"),
    ] = None,
    limit: Annotated[int, Query(ge=1, le=MAX_PAGE, description="Page size")] = 100,
    lifecycle: Annotated[LifecycleState | None, Query(description="The operator's state")] = None,
) -> Response:
    # any datetime the parser accepts (years 1..9999, offsets up to +-24 h) is a valid bound: the store
    # compares it exactly with its clamped times; comparing in exact ns cannot overflow like astimezone()
    if since is not None and until is not None and exact_ns(since) > exact_ns(until):
        raise unprocessable([{"name": "until", "reason": "must not be before since"}])
    q = AlertQuery(vehicle_id=vehicle_id, kind=kind, severity=severity, status=status, since=since, until=until,
                   lifecycle=lifecycle)
    try:
        page = repo.query(q, cursor=cursor, limit=limit)
    except ValueError:
        if cursor is None:
            raise
        raise unprocessable([{"name": "cursor", "reason": BAD_CURSOR}]) from None
    return json_body(AlertPage(items=page.items, next_cursor=page.next_cursor))


@router.get(
    "/stream",
    summary="Live alert changes (server-sent events)",
    description="`event: alert`, `id:` the store's change sequence, `data:` the Alert JSON, on every create, "
    "update and lifecycle change. Resumes after `Last-Event-ID` (header, as a browser's EventSource sends "
    "it on reconnect, or `last_event_id`), also after a detector restart; without either it starts now. "
    "A `: ping` comment every 15 s of quiet. A client that stops reading is cut off (resume with its last id).",
    response_class=EventSourceResponse,
    responses=responses(422, 503),
    dependencies=[Depends(admitted("alerts"))],
)
async def alert_stream(
    streams: StreamsDep,
    last_event_id: Annotated[int | None, Query(ge=0, le=2**62, description="Resume after this change")] = None,
    last_event_id_header: Annotated[str | None, Header(alias="Last-Event-ID", include_in_schema=False)] = None,
) -> AsyncIterator[ServerSentEvent]:
    async for event in streams.alerts(parse_last_event_id(last_event_id_header, last_event_id)):
        yield event


@router.get("/{alert_id}", summary="One alert", responses=responses(404, 422))
def get_alert(alert_id: AlertId, repo: Repo) -> Alert:
    alert = repo.get(alert_id)
    if alert is None:
        raise ProblemError(404, f"no alert with id {alert_id}")  # pattern-checked: safe to echo
    return alert


def _change(repo: Repo, alert_id: str, action: str, fn: Callable[[Alert], Alert]) -> Alert:
    try:
        alert = repo.update(alert_id, fn, action)
    except lifecycle.LifecycleConflict as exc:
        raise ProblemError(409, str(exc)) from None
    if alert is None:
        raise ProblemError(404, f"no alert with id {alert_id}")
    return alert


def _now() -> datetime:
    return datetime.now(UTC)


@router.post("/{alert_id}/ack", summary="Acknowledge an alert", responses=_WRITE,
             description="The operator takes it on (lifecycle `acknowledged`; idempotent). Recorded in the audit "
             "trail with the principal of the bearer token. A resolved alert cannot be acknowledged (409).")
def acknowledge(alert_id: AlertId, repo: Repo, actor: Writer, body: LifecycleNote | None = None) -> Alert:
    note = body.comment if body else None
    return _change(repo, alert_id, "ack", lambda a: lifecycle.acknowledge(a, actor, _now(), note))


@router.post("/{alert_id}/resolve", summary="Resolve an alert", responses=_WRITE,
             description="The operator closes it (lifecycle `resolved`; idempotent; the detector reopens it if "
             "the problem fires again). Recorded in the audit trail; a webhook receiver is told it ended.")
def resolve(alert_id: AlertId, repo: Repo, actor: Writer, body: LifecycleNote | None = None) -> Alert:
    note = body.comment if body else None
    return _change(repo, alert_id, "resolve", lambda a: lifecycle.resolve(a, actor, _now(), note))


@router.post("/{alert_id}/comments", summary="Comment on an alert", status_code=201, responses=_WRITE)
def add_comment(alert_id: AlertId, body: NewComment, repo: Repo, actor: Writer) -> Alert:
    return _change(repo, alert_id, "comment", lambda a: lifecycle.comment(a, actor, _now(), body.text))
