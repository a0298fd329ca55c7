"""The alert lifecycle (pure): acknowledge, resolve, comment, silences, and what survives a merge.

``lifecycle.state`` is the operator's view, separate from the detector's ``status``:

- ``open`` -> ``acknowledged`` (``ack``) -> ``resolved`` (``resolve``; also straight from open).
  Acknowledging an acknowledged alert, or resolving a resolved one, changes nothing (idempotent,
  no audit entry; a comment given with it is still recorded). Acknowledging a resolved alert is a
  conflict (409).
- Every change appends an :class:`~tod_detector.model.AuditEntry` (who, when, what) to
  ``lifecycle.audit``; entries are never rewritten. The actor is the principal of the writer's
  bearer token (:mod:`tod_common.tokens`), ``detector`` for what the detector itself does.
- The detector re-raising or merging the same fingerprint keeps the lifecycle (an acknowledgement
  survives); only a *resolved* alert that the detector raises firing again after it had stopped
  firing is reopened (``reopened`` by ``detector``), since the problem is back.
- ``silenced_by`` lists the active silences that matched at the alert's last change; a silence
  starting to match adds a ``silenced`` entry (actor: the silence's creator), expiring one through
  the API adds ``unsilenced`` (actor: who expired it).

Bounds: a comment is at most :data:`MAX_TEXT_CHARS`; an alert's trail takes at most
:data:`MAX_AUDIT` operator entries (then a write is a 409, never a silent loss), and the
detector's own entries stop at :data:`MAX_AUDIT_TOTAL` (``silenced_by`` is still kept current).
"""

from __future__ import annotations

from datetime import datetime

from tod_detector.model import Alert, AlertStatus, AuditAction, AuditEntry, Lifecycle, LifecycleState
from tod_detector.silencing import Silence, matches, silencing

MAX_TEXT_CHARS = 2000
MAX_AUDIT = 500
MAX_AUDIT_TOTAL = 1000
DETECTOR = "detector"


class LifecycleConflict(Exception):
    """The change does not apply to the alert's current lifecycle (answered 409)."""


def _entry(now: datetime, actor: str, action: AuditAction, text: str | None = None) -> AuditEntry:
    return AuditEntry(at=now, actor=actor, action=action, text=text)


def _operator(lc: Lifecycle, entries: list[AuditEntry], state: LifecycleState | None = None) -> Lifecycle:
    if len(lc.audit) + len(entries) > MAX_AUDIT:
        raise LifecycleConflict(f"the audit trail of this alert is full ({MAX_AUDIT} entries)")
    return lc.model_copy(update={"audit": [*lc.audit, *entries], "state": state or lc.state})


def _with(alert: Alert, lc: Lifecycle) -> Alert:
    return alert.model_copy(update={"lifecycle": lc})


def acknowledge(alert: Alert, actor: str, now: datetime, comment: str | None = None) -> Alert:
    lc = alert.lifecycle
    if lc.state is LifecycleState.RESOLVED:
        raise LifecycleConflict("a resolved alert cannot be acknowledged")
    entries = [] if lc.state is LifecycleState.ACKNOWLEDGED else [_entry(now, actor, AuditAction.ACK, comment)]
    if not entries and comment:
        entries = [_entry(now, actor, AuditAction.COMMENT, comment)]
    return _with(alert, _operator(lc, entries, LifecycleState.ACKNOWLEDGED))


def resolve(alert: Alert, actor: str, now: datetime, comment: str | None = None) -> Alert:
    lc = alert.lifecycle
    entries = [] if lc.state is LifecycleState.RESOLVED else [_entry(now, actor, AuditAction.RESOLVE, comment)]
    if not entries and comment:
        entries = [_entry(now, actor, AuditAction.COMMENT, comment)]
    return _with(alert, _operator(lc, entries, LifecycleState.RESOLVED))


def comment(alert: Alert, actor: str, now: datetime, text: str) -> Alert:
    return _with(alert, _operator(alert.lifecycle, [_entry(now, actor, AuditAction.COMMENT, text)]))


def _system(lc: Lifecycle, entries: list[AuditEntry], **update: object) -> Lifecycle:
    room = max(MAX_AUDIT_TOTAL - len(lc.audit), 0)
    return lc.model_copy(update={"audit": [*lc.audit, *entries[:room]], **update})


def silenced(lc: Lifecycle, active: list[Silence], now: datetime) -> Lifecycle:
    """``lc`` with ``silenced_by`` = the ids of ``active`` (the active silences matching the alert now)."""
    ids = [s.id for s in active]
    if ids == lc.silenced_by:
        return lc
    new = [_entry(now, s.createdBy, AuditAction.SILENCED, f"{s.id}: {s.comment[:200]}")
           for s in active if s.id not in lc.silenced_by]
    return _system(lc, new, silenced_by=ids)


def silence_applied(alert: Alert, silence: Silence, active: list[Silence], now: datetime) -> Alert:
    """``alert`` once the new ``silence`` exists (``active``: every active silence); the same object if it does
    not match."""
    if not matches(silence, alert):
        return alert
    lc = silenced(alert.lifecycle, silencing(active, alert, now), now)
    return alert if lc is alert.lifecycle else _with(alert, lc)


def unsilenced(alert: Alert, silence: Silence, actor: str, now: datetime) -> Alert:
    """``alert`` after ``silence`` was expired by ``actor`` (unchanged if it did not list it)."""
    lc = alert.lifecycle
    if silence.id not in lc.silenced_by:
        return alert
    entry = _entry(now, actor, AuditAction.UNSILENCED, silence.id)
    return _with(alert, _system(lc, [entry], silenced_by=[i for i in lc.silenced_by if i != silence.id]))


def merged(old: Alert, status: AlertStatus, active: list[Silence], now: datetime) -> Lifecycle:
    """The lifecycle of ``old`` after the detector merged an observation with ``status`` into it."""
    lc = old.lifecycle
    if lc.state is LifecycleState.RESOLVED and status is AlertStatus.FIRING and old.status is not AlertStatus.FIRING:
        lc = _system(lc, [_entry(now, DETECTOR, AuditAction.REOPENED, "raised again by the detector")],
                     state=LifecycleState.OPEN)
    return silenced(lc, active, now)


def fresh(active: list[Silence], now: datetime) -> Lifecycle:
    """The lifecycle of a new alert that ``active`` silences match."""
    return silenced(Lifecycle(), active, now)
