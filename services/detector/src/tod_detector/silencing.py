"""Silences (Alertmanager-style): matchers over an alert's labels with a time window (pure).

A silence has one or more matchers ``{"name", "value", "isRegex", "isEqual"}`` on the labels
``vehicle_id``, ``kind``, ``severity`` and ``intersection_id`` (an alert without an intersection has
the empty value there); it matches an alert when every matcher does (``=``, ``!=``, ``=~``, ``!~``; a
regex is anchored at both ends, as in Alertmanager). Its state is ``pending`` before ``startsAt``,
``active`` until ``endsAt``, ``expired`` after (an expired silence stays listed; ``DELETE`` expires it
now). A silenced alert is still stored, shown and audited: silences only suppress notification
(the webhook) and are visible in the alert's ``lifecycle.silenced_by``.

Regexes come from writers but run on every stored alert, so they are bounded: at most
:data:`MAX_VALUE_CHARS` characters, at most :data:`MAX_QUANTIFIERS` quantifiers and no quantified
group (``(a+)+``), which keeps matching an alert's short labels polynomial (no catastrophic
backtracking).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from datetime import datetime, timedelta
from enum import StrEnum
from functools import lru_cache
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from tod_detector.model import Alert, NewAlert
from tod_detector.repository import clamp_time

LABELS = ("vehicle_id", "kind", "severity", "intersection_id")
MAX_MATCHERS = 16
MAX_VALUE_CHARS = 128
MAX_QUANTIFIERS = 3
MAX_COMMENT_CHARS = 1000
MAX_DURATION = timedelta(days=366)
SILENCE_ID_PATTERN = r"^sil-[0-9A-Z]{26}$"
_QUANTIFIED_GROUP = re.compile(r"\)(?:[*+?]|\{[0-9,]*\})")
_QUANTIFIER = re.compile(r"(?<!\\)(?:[*+?]|\{[0-9,]*\})")

LabelName = Literal["vehicle_id", "kind", "severity", "intersection_id"]


class SilenceState(StrEnum):
    PENDING = "pending"
    ACTIVE = "active"
    EXPIRED = "expired"


class _Model(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class Matcher(_Model):
    name: LabelName
    value: str = Field(max_length=MAX_VALUE_CHARS)
    isRegex: bool = False
    isEqual: bool = True

    @model_validator(mode="after")
    def _bounded_regex(self) -> Matcher:
        if self.isRegex:
            if _QUANTIFIED_GROUP.search(self.value) or len(_QUANTIFIER.findall(self.value)) > MAX_QUANTIFIERS:
                raise ValueError(f"a regex may have at most {MAX_QUANTIFIERS} quantifiers and no quantified group")
            try:
                _compiled(self.value)
            except re.error:
                raise ValueError("not a valid regular expression") from None
        return self


class SilenceSpec(_Model):
    """What a writer posts (``createdBy`` is the token's principal, never part of the body)."""

    matchers: list[Matcher] = Field(min_length=1, max_length=MAX_MATCHERS)
    startsAt: datetime | None = Field(default=None, description="Default: now")
    endsAt: datetime
    comment: str = Field(min_length=1, max_length=MAX_COMMENT_CHARS)

    @field_validator("startsAt", "endsAt")
    @classmethod
    def _aware(cls, v: datetime | None) -> datetime | None:
        """Aware UTC inside the store's range (naive = UTC; never overflows); the window is checked later."""
        return None if v is None else clamp_time(v)


class SilenceStatus(_Model):
    state: SilenceState


class Silence(_Model):
    id: str = Field(pattern=SILENCE_ID_PATTERN)
    matchers: list[Matcher]
    startsAt: datetime
    endsAt: datetime
    createdBy: str
    comment: str
    updatedAt: datetime
    status: SilenceStatus


class SilenceList(_Model):
    items: list[Silence]


def state_at(silence: Silence, now: datetime) -> SilenceState:
    if now < silence.startsAt:
        return SilenceState.PENDING
    if now < silence.endsAt:
        return SilenceState.ACTIVE
    return SilenceState.EXPIRED


def with_status(silence: Silence, now: datetime) -> Silence:
    """``silence`` with its ``status`` as of ``now``."""
    state = state_at(silence, now)
    if silence.status.state is state:
        return silence
    return silence.model_copy(update={"status": SilenceStatus(state=state)})


def new_silence(spec: SilenceSpec, silence_id: str, created_by: str, now: datetime) -> Silence:
    """A silence from ``spec``; ``ValueError`` for an empty or too long window."""
    starts = spec.startsAt or now
    if spec.endsAt <= starts:
        raise ValueError("endsAt must be after startsAt (or after now)")
    if spec.endsAt - starts > MAX_DURATION:
        raise ValueError("a silence may last at most 366 days")
    if spec.endsAt <= now:
        raise ValueError("endsAt must be in the future")
    s = Silence(id=silence_id, matchers=spec.matchers, startsAt=starts, endsAt=spec.endsAt, createdBy=created_by,
                comment=spec.comment, updatedAt=now, status=SilenceStatus(state=SilenceState.ACTIVE))
    return with_status(s, now)


def expired(silence: Silence, now: datetime) -> Silence:
    """``silence`` ended now (an already expired one is returned as it is)."""
    if state_at(silence, now) is SilenceState.EXPIRED:
        return with_status(silence, now)
    ends = max(now, silence.startsAt)
    return silence.model_copy(update={"endsAt": ends, "updatedAt": now,
                                      "status": SilenceStatus(state=SilenceState.EXPIRED)})


@lru_cache(maxsize=1024)
def _compiled(pattern: str) -> re.Pattern[str]:
    return re.compile(f"^(?:{pattern})$")


def labels(alert: NewAlert | Alert) -> dict[str, str]:
    return {"vehicle_id": alert.vehicle_id, "kind": alert.kind.value, "severity": alert.severity.value,
            "intersection_id": alert.intersection_id or ""}


def matches(silence: Silence, alert: NewAlert | Alert) -> bool:
    values = labels(alert)
    for m in silence.matchers:
        v = values[m.name]
        hit = _compiled(m.value).match(v) is not None if m.isRegex else v == m.value
        if hit != m.isEqual:
            return False
    return True


def silencing(silences: Sequence[Silence], alert: NewAlert | Alert, now: datetime) -> list[Silence]:
    """The active silences of ``silences`` that match ``alert`` at ``now``."""
    return [s for s in silences if state_at(s, now) is SilenceState.ACTIVE and matches(s, alert)]
