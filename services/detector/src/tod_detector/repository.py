"""The alert repository interface (SQLite is the embedded default; PostgreSQL later) and the store's time range.

Time range: every stored time (``starts_at``, ``ends_at``, ``updated_at``) lies in
``[STORE_MIN, STORE_MAX]`` = 1970-01-01T00:00:00Z .. 2200-01-01T00:00:00Z (integer ns
since the epoch fit a signed 64-bit column with room to spare, and a ULID's 48-bit
ms timestamp too). A time outside it, which the model allows (any ``datetime``,
years 1..9999, any UTC offset, naive = UTC), is stored as the nearest bound
(:func:`clamp_time`), so no datetime ever makes a write fail. Query bounds
(``since``/``until``) are compared exactly against the stored (clamped) times:
a bound before the range selects from the start, one after it up to the end.
The helpers are pure and never raise for any ``datetime``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from typing import TYPE_CHECKING, Protocol

from tod_detector.model import Alert, AlertKind, AlertStatus, LifecycleState, NewAlert, Severity

if TYPE_CHECKING:
    from tod_detector.silencing import Silence, SilenceSpec

MAX_PAGE = 1000

STORE_MIN = datetime(1970, 1, 1, tzinfo=UTC)
STORE_MAX = datetime(2200, 1, 1, tzinfo=UTC)
_EPOCH_NAIVE = datetime(1970, 1, 1)
_US = timedelta(microseconds=1)


def exact_ns(dt: datetime) -> int:
    """Integer ns since the epoch of any ``datetime`` (naive = UTC); exact, unbounded, never raises.

    (``dt.astimezone(UTC)`` overflows for ``0001-01-01T00:00:00+14:00``; timedelta arithmetic does not.)
    """
    delta = dt.replace(tzinfo=None) - _EPOCH_NAIVE
    offset = dt.utcoffset() if dt.tzinfo is not None else None
    if offset:
        delta -= offset
    return (delta // _US) * 1000


STORE_MIN_NS = exact_ns(STORE_MIN)
STORE_MAX_NS = exact_ns(STORE_MAX)


def clamp_ns(ns: int) -> int:
    return min(max(ns, STORE_MIN_NS), STORE_MAX_NS)


def from_ns(ns: int) -> datetime:
    """The aware UTC datetime of ``ns`` (clamped to the store's range first)."""
    return STORE_MIN + timedelta(microseconds=(clamp_ns(ns) - STORE_MIN_NS) // 1000)


def clamp_time(dt: datetime) -> datetime:
    """``dt`` as an aware UTC datetime inside ``[STORE_MIN, STORE_MAX]`` (the same instant when it is inside)."""
    return from_ns(exact_ns(dt))


def bound_ns(dt: datetime) -> int:
    """A query bound in ns, exact against stored times: held to one ns beyond the range (fits int64)."""
    return min(max(exact_ns(dt), STORE_MIN_NS - 1), STORE_MAX_NS + 1)


# A page cursor is base64url("v1.<row id>") without padding (opaque to clients). CURSOR_PATTERN matches exactly
# the cursors of row ids with 1..18 decimal digits, so every string it matches is accepted (one past every row
# simply gives an empty page) and the OpenAPI document can state it: "djEu" encodes "v1.", each group of
# three digits (bytes 0x30..0x39) four characters, one or two trailing digits two or three characters.
_DIGITS3 = "(?:[MN][DTjz]|O[DT])[AEIMQUYcgk][w-z0-5]"
_DIGITS1 = "(?:[MN][AQgw]|O[AQ])"
_DIGITS2 = "(?:[MN][DTjz]|O[DT])[AEIMQUYcgk]"
CURSOR_PATTERN = f"^djEu(?:(?:{_DIGITS3}){{1,6}}|(?:{_DIGITS3}){{0,5}}(?:{_DIGITS1}|{_DIGITS2}))$"


@dataclass(frozen=True)
class AlertQuery:
    vehicle_id: str | None = None
    kind: AlertKind | None = None
    severity: Severity | None = None
    status: AlertStatus | None = None
    since: datetime | None = None  # starts_at >= since
    until: datetime | None = None  # starts_at < until
    lifecycle: LifecycleState | None = None


@dataclass(frozen=True)
class Page:
    items: list[Alert]
    next_cursor: str | None


@dataclass(frozen=True)
class Change:
    """One stored change of an alert: ``seq`` is the store's change sequence (persisted, increasing, never
    reused, shared by every writer of the store), ``alert`` the alert as stored by it, ``action`` what
    changed it (``created``, ``updated`` by the detector; ``ack``, ``resolve``, ``comment``, ``silenced``,
    ``unsilenced`` by an operator; ``replayed`` for a change read back by :meth:`AlertRepository.changes`)."""

    seq: int
    alert: Alert
    action: str = "replayed"


#: Called by a store after each committed change (from the writing thread; must not block).
ChangeListener = Callable[[Change], None]
#: At most this many silences are kept (expired ones are deleted after :data:`SILENCE_KEEP_EXPIRED`).
MAX_SILENCES = 10_000
SILENCE_KEEP_EXPIRED = timedelta(days=30)
#: A new silence is applied to at most this many unresolved stored alerts (newest first).
SILENCE_APPLY_MAX = 10_000


class SilenceLimit(Exception):
    """The store holds :data:`MAX_SILENCES` silences already (answered 409)."""


class AlertRepository(Protocol):
    def upsert(self, alert: NewAlert) -> tuple[Alert, bool]:
        """Store a new alert, or merge into the one with the same fingerprint; (stored, created).

        Never raises for any value the model allows (times are clamped to the store's range);
        storage failures (locked, read-only, disk full) propagate, and so does a fingerprint
        reused for another vehicle or kind (``ValueError``: a caller bug).
        """
        ...

    def get(self, alert_id: str) -> Alert | None: ...

    def query(self, q: AlertQuery, *, cursor: str | None = None, limit: int = 100) -> Page:
        """Newest first; ``cursor`` from a previous page (stable under concurrent inserts and pruning)."""
        ...

    def update(self, alert_id: str, change: Callable[[Alert], Alert], action: str) -> Alert | None:
        """Apply ``change`` (a pure lifecycle transition) to the stored alert atomically; ``None`` if unknown.

        Exceptions of ``change`` (e.g. a lifecycle conflict) propagate and nothing is written.
        """
        ...

    def changes(self, after: int, limit: int = 500) -> list[Change]:
        """The alerts changed after change ``after``, in change order (each alert with its latest change)."""
        ...

    def last_change(self) -> int:
        """The newest change sequence (0 for an empty store)."""
        ...

    def firing_by_vehicle(self) -> dict[str, tuple[int, Severity]]:
        """Per vehicle with firing alerts: their number and the worst severity (one query)."""
        ...

    def silences(self) -> list[Silence]:
        """Every kept silence, newest first, with its status as of now."""
        ...

    def get_silence(self, silence_id: str) -> Silence | None: ...

    def add_silence(self, spec: SilenceSpec, created_by: str) -> Silence:
        """Store a new silence and apply it to the matching unresolved alerts (``ValueError`` for a bad
        window, :class:`SilenceLimit` when full)."""
        ...

    def expire_silence(self, silence_id: str, actor: str) -> Silence | None:
        """End a silence now (the alerts it silenced record it); ``None`` if unknown."""
        ...

    def listen(self, listener: ChangeListener) -> None:
        """Call ``listener`` after every committed change (exceptions are logged, never fail the write)."""
        ...

    def writable(self) -> bool: ...

    def close(self) -> None: ...
