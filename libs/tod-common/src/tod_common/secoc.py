"""Message authentication in the manner of AUTOSAR SecOC: authenticator, freshness, verification.

Every ControlCommand, Telemetry, Mission and ContextEvent may carry an ``Authenticator``
(field 30: ``key_id``, ``alg``, ``epoch``, ``tag``). The tag covers (:func:`auth_input`)::

    "tod-secoc/1" 0x00 | lp(message type) | lp(binding) | lp(key_id) | lp(alg) | epoch (8 bytes, BE)
                       | the message serialized deterministically with the auth field cleared

(``lp`` = 4-byte big-endian length, then the UTF-8 bytes). The **binding** is
``tod/<vehicle>/<stream family>``: ``cmd`` for ``cmd/operator`` and ``cmd/vehicle``,
``telemetry`` for ``telemetry/raw`` and ``telemetry``, ``mission``, ``context``. It binds
the vehicle and the stream, not the literal key, so that the relay hop (the MITM forwards
``cmd/operator`` to ``cmd/vehicle`` and ``telemetry/raw`` to ``telemetry``) keeps a
message it did not change valid, while a payload of another type, of another vehicle or
on another stream fails. The header's ``seq`` and ``t_sim`` are inside the serialized
message, so they are authenticated: they are the freshness value.

Algorithms and roles (:data:`POLICY`): commands are signed by the ``operator`` and
telemetry by the ``vehicle`` with ``hmac-sha256-128`` (HMAC-SHA256 truncated to 16 bytes,
under the per-vehicle key derived from the role's master, :mod:`tod_common.keyring`);
missions by the ``operator`` and context events by the ``operator`` or the
``infrastructure`` with ``ed25519``, so that the detector and the vehicles, which hold
only public keys of those roles in principle, cannot forge them.

Freshness (:class:`Freshness`): per stream (binding + signer role) the verifier keeps the
current ``epoch`` (random 63-bit per publisher start), its last accepted ``seq``, the
newest ``t_sim`` and the newest ``t_wall_ns``. It rejects as ``stale``:

- ``seq <= last`` in the current epoch (a replay; missions accept ``seq == last``: the
  queryable re-delivers the same mission);
- ``t_sim`` more than :data:`T_SIM_WINDOW_S` (5 s of simulation time) behind the newest
  ``t_sim`` of that epoch;
- a new epoch whose ``t_wall_ns`` is older than the previous epoch's newest ``t_wall_ns``
  minus :data:`EPOCH_SKEW_S` (2 s), or one of the last :data:`RETIRED_EPOCHS` retired
  epochs (a replay of an earlier run);
- the first message of a stream the verifier does not know (first contact, or its state
  was evicted) or of a new epoch whose ``t_wall_ns`` is more than :data:`MAX_AGE_S` (60 s)
  older than the receiver's clock (missions excepted: a mission is a document, queried
  long after it was issued).

State is bounded (LRU of ``max_streams``); it is updated only by messages whose tag
verified, so forgeries cannot poison it. Failures have a bounded reason
(:data:`REASONS`): ``missing`` (no authenticator where one is required), ``unknown_key``
(key id not held, wrong algorithm or a role that may not sign this type), ``bad_tag``,
``stale``. Services reject them with reason ``auth`` and count the detail.

``python -m tod_common.secoc_bench`` prints the cost of signing and verifying.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import os
import struct
import sys
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

from cryptography.exceptions import InvalidSignature
from google.protobuf.message import Message
from prometheus_client import CollectorRegistry, Counter, Histogram

from tod_common.auth_settings import AuthSettings as AuthSettings
from tod_common.badinput import RejectCounter
from tod_common.keyring import ALG_ED25519, ALG_HMAC, ENV_FILE, Key, KeyFileError, Keyring, load_keyring, mode_warning
from tod_common.metrics_http import observe_many

DOMAIN: Final = b"tod-secoc/1\x00"
TAG_BYTES: Final = {ALG_HMAC: 16, ALG_ED25519: 64}
#: Bounded failure reasons (label values of ``tod_<service>_auth_failures_total{reason}``).
REASONS: Final = ("missing", "unknown_key", "bad_tag", "stale")
#: The rejection reason services count in ``tod_<service>_rejected_messages_total{reason}``.
REJECT_REASON: Final = "auth"
AUTH_FIELD: Final = "auth"
#: Who may sign what, with which algorithm: message type -> (algorithm, roles).
POLICY: Final[dict[str, tuple[str, frozenset[str]]]] = {
    "tod.v1.ControlCommand": (ALG_HMAC, frozenset({"operator"})),
    "tod.v1.Telemetry": (ALG_HMAC, frozenset({"vehicle"})),
    "tod.v1.Mission": (ALG_ED25519, frozenset({"operator"})),
    "tod.v1.ContextEvent": (ALG_ED25519, frozenset({"operator", "infrastructure"})),
}
#: Stream (key suffix after tod/<vehicle>/) -> its family in the binding.
FAMILIES: Final = {"cmd/operator": "cmd", "cmd/vehicle": "cmd", "telemetry/raw": "telemetry",
                   "telemetry": "telemetry", "mission": "mission", "context": "context"}
T_SIM_WINDOW_S: Final = 5.0
EPOCH_SKEW_S: Final = 2.0
MAX_AGE_S: Final = 60.0
RETIRED_EPOCHS: Final = 8
#: Types whose current message may be delivered again (same seq): the mission put and its queryable.
REPEATABLE: Final = frozenset({"tod.v1.Mission"})
EPOCH_MAX: Final = 2**63 - 1


class AuthError(Exception):
    """A message that failed authentication; ``reason`` is one of :data:`REASONS`."""

    def __init__(self, reason: str, detail: str) -> None:
        assert reason in REASONS, reason
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


def new_epoch() -> int:
    """A random non-zero 63-bit epoch (fits every signed 64-bit integer)."""
    return (int.from_bytes(os.urandom(8), "big") & EPOCH_MAX) or 1


def binding(vehicle_id: str, stream: str) -> str:
    """``tod/<vehicle>/<family>`` of a stream (ValueError for a stream that is not authenticated)."""
    fam = FAMILIES.get(stream)
    if fam is None:
        raise ValueError(f"stream {stream!r} carries no authenticator")
    return f"tod/{vehicle_id}/{fam}"


def _lp(data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + data


def auth_input(type_name: str, bind: str, key_id: str, alg: str, epoch: int, body: bytes) -> bytes:
    """The byte string the tag covers (see the module doc)."""
    return b"".join((DOMAIN, _lp(type_name.encode()), _lp(bind.encode()), _lp(key_id.encode()),
                     _lp(alg.encode()), struct.pack(">Q", epoch), body))


def _mac(keyring: Keyring, key: Key, vehicle_id: str, data: bytes) -> bytes:
    return keyring.mac(key, vehicle_id, data)[: TAG_BYTES[ALG_HMAC]]


def _header(msg: Message) -> Any:
    m: Any = msg
    return m.header


def _header_vehicle(msg: Message) -> str:
    return str(_header(msg).vehicle_id)


# -- signing ---------------------------------------------------------------------------------------

class Signer:
    """Signs the messages of one publisher role; one epoch per instance (i.e. per publisher start).

    ``sign(msg, stream)`` sets ``msg.auth`` (the vehicle comes from ``msg.header.vehicle_id``);
    ``payload(msg, stream)`` signs and serializes. ``resign`` (the MITM's ``insider``) recomputes
    the tag of a message it changed under the key id, algorithm and epoch it already carries.
    """

    def __init__(self, keyring: Keyring, role: str, *, epoch: int | None = None) -> None:
        self.keyring = keyring
        self.role = role
        self.epoch = new_epoch() if epoch is None else epoch
        if not 0 <= self.epoch <= EPOCH_MAX:
            raise ValueError("epoch must be in [0, 2^63 - 1]")

    def can_sign(self, type_name: str) -> bool:
        alg, roles = POLICY[type_name]
        return self.role in roles and self.keyring.signing_key(self.role, alg) is not None

    def sign(self, msg: Message, stream: str) -> None:
        type_name = msg.DESCRIPTOR.full_name
        alg, roles = POLICY[type_name]
        if self.role not in roles:
            raise ValueError(f"role {self.role} may not sign {type_name}")
        key = self.keyring.signing_key(self.role, alg)
        if key is None:
            raise ValueError(f"no current {alg} signing key of role {self.role} in the keyring")
        self._tag(msg, stream, key, self.epoch)

    def payload(self, msg: Message, stream: str) -> bytes:
        self.sign(msg, stream)
        return msg.SerializeToString()

    def _tag(self, msg: Message, stream: str, key: Key, epoch: int) -> None:
        type_name = msg.DESCRIPTOR.full_name
        vid = _header_vehicle(msg)
        msg.ClearField(AUTH_FIELD)
        data = auth_input(type_name, binding(vid, stream), key.id, key.alg, epoch,
                          msg.SerializeToString(deterministic=True))
        if key.alg == ALG_HMAC:
            tag = _mac(self.keyring, key, vid, data)
        else:
            assert key.private is not None
            tag = key.private.sign(data)
        auth = getattr(msg, AUTH_FIELD)
        auth.key_id, auth.alg, auth.epoch, auth.tag = key.id, key.alg, epoch, tag


def resign(keyring: Keyring, msg: Message, stream: str) -> bool:
    """Recompute the tag of ``msg`` (changed by an insider holding the symmetric keys) under the key id and
    epoch it carries; True if re-signed. Only HMAC keys are used: an insider of the link holds what a vehicle
    or the operator's link endpoint holds, never the Ed25519 signing keys of missions and context events."""
    if not msg.HasField(AUTH_FIELD):
        return False
    auth = getattr(msg, AUTH_FIELD)
    key = keyring.get(str(auth.key_id))
    if key is None or key.alg != ALG_HMAC or key.secret is None:
        return False
    Signer(keyring, key.role, epoch=int(auth.epoch))._tag(msg, stream, key, int(auth.epoch))
    return True


# -- freshness -------------------------------------------------------------------------------------

@dataclass(slots=True)
class _Stream:
    epoch: int
    last_seq: int
    newest_t_sim: float
    newest_wall_ns: int
    retired: deque[int] = field(default_factory=lambda: deque(maxlen=RETIRED_EPOCHS))


class Freshness:
    """Per-stream replay and staleness state (see the module doc); not thread-safe (the verifier locks)."""

    def __init__(self, max_streams: int, *, window_s: float = T_SIM_WINDOW_S, skew_s: float = EPOCH_SKEW_S,
                 max_age_s: float | None = MAX_AGE_S, clock_ns: Callable[[], int] = time.time_ns) -> None:
        if max_streams < 1:
            raise ValueError("max_streams must be >= 1")
        self.max_streams = max_streams
        self.window_s = window_s
        self.skew_ns = int(skew_s * 1e9)
        self.max_age_ns = None if max_age_s is None else int(max_age_s * 1e9)
        self._clock_ns = clock_ns
        self._streams: OrderedDict[tuple[str, str], _Stream] = OrderedDict()

    def __len__(self) -> int:
        return len(self._streams)

    def _too_old(self, wall_ns: int, repeatable: bool) -> bool:
        return (not repeatable and self.max_age_ns is not None
                and wall_ns < self._clock_ns() - self.max_age_ns)

    def check(self, stream: tuple[str, str], epoch: int, seq: int, t_sim: float, wall_ns: int,
              repeatable: bool = False) -> str | None:
        """None if fresh (and then recorded), else why not (a detail for the log)."""
        st = self._streams.get(stream)
        if st is None:
            if self._too_old(wall_ns, repeatable):
                return "first message of the stream is older than the receiver's clock allows"
            self._streams[stream] = _Stream(epoch, seq, t_sim, wall_ns)
            while len(self._streams) > self.max_streams:
                self._streams.popitem(last=False)
            return None
        self._streams.move_to_end(stream)
        if epoch != st.epoch:
            if epoch in st.retired:
                return f"epoch {epoch} was retired"
            if wall_ns < st.newest_wall_ns - self.skew_ns or self._too_old(wall_ns, repeatable):
                return f"new epoch {epoch} is older than the current one"
            st.retired.append(st.epoch)
            st.epoch, st.last_seq, st.newest_t_sim = epoch, seq, t_sim
            st.newest_wall_ns = max(st.newest_wall_ns, wall_ns)
            return None
        if seq < st.last_seq or (seq == st.last_seq and not repeatable):
            return f"seq {seq} <= last accepted {st.last_seq}"
        if t_sim < st.newest_t_sim - self.window_s:
            return f"t_sim {t_sim:.3f} more than {self.window_s:g} s behind {st.newest_t_sim:.3f}"
        st.last_seq = seq
        st.newest_t_sim = max(st.newest_t_sim, t_sim)
        st.newest_wall_ns = max(st.newest_wall_ns, wall_ns)
        return None


# -- verification ----------------------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class Verdict:
    """An accepted message: ``role`` is the verified signer role, None when it carried no (checked) authenticator
    and authentication is not required."""

    role: str | None
    key_id: str | None = None

    @property
    def authenticated(self) -> bool:
        return self.role is not None


UNAUTHENTICATED: Final = Verdict(None)


class Verifier:
    """Checks authenticators and freshness (thread-safe).

    ``keyring`` None = authentication off: every message is accepted unauthenticated (``require``
    must then be False). With a keyring, a message that carries an authenticator is always checked;
    one without is accepted unauthenticated unless ``require`` (then ``missing``).
    """

    def __init__(self, keyring: Keyring | None, *, require: bool, max_streams: int = 4096,
                 window_s: float = T_SIM_WINDOW_S, skew_s: float = EPOCH_SKEW_S,
                 max_age_s: float | None = MAX_AGE_S, clock_ns: Callable[[], int] = time.time_ns) -> None:
        if require and keyring is None:
            raise ValueError("require_auth needs a keyring (a key file)")
        self.keyring = keyring
        self.require = require
        self.freshness = Freshness(max_streams, window_s=window_s, skew_s=skew_s, max_age_s=max_age_s,
                                   clock_ns=clock_ns)
        self._lock = threading.Lock()  # the freshness state and the caches below
        #: (key id, vehicle, type, binding, epoch) -> (key, HMAC state after the prefix), least recently used first
        self._prefixed: OrderedDict[tuple[str, str, str, str, int], tuple[Key, Any]] = OrderedDict()
        self._max_prefixed = max_streams
        self._verdicts: dict[tuple[str, str], Verdict] = {}

    @property
    def enabled(self) -> bool:
        return self.keyring is not None

    def verify(self, msg: Message, stream: str) -> Verdict:
        """The verdict on a decoded message that arrived on ``tod/<msg.header.vehicle_id>/<stream>``;
        raises :class:`AuthError` when it must be rejected. The authenticator is consumed: ``msg.auth`` is
        cleared once it was read (what it said is in the verdict), nothing else of ``msg`` changes.

        Cost (~3 us for a telemetry sample, HMAC): the type's policy, the keyed HMAC state that already absorbed
        the stream's prefix (domain, type, binding, key id, algorithm, epoch) and the verdict are cached, so a
        message costs one deterministic serialization (~0.5 us), a state copy and the hashing of its bytes.
        The tag is not checked over the received bytes with the authenticator cut out: that skips only the
        serialization, and it would accept what a key holder signed over a non-canonical encoding, which the
        canonical form rejects (``bad_tag``); telling the two apart needs the serialization again."""
        keyring = self.keyring
        if keyring is None:
            return UNAUTHENTICATED
        if not msg.HasField(AUTH_FIELD):
            if self.require:
                raise AuthError("missing", f"{msg.DESCRIPTOR.name} without an authenticator")
            return UNAUTHENTICATED
        cls = type(msg)
        info = _TYPES.get(cls) or _type_info(cls)
        type_name, want_alg, roles, repeatable = info
        m: Any = msg
        h = m.header
        vid = str(h.vehicle_id)
        bind = binding(vid, stream)
        auth: Any = m.auth
        key_id, alg, epoch, tag = str(auth.key_id), str(auth.alg), int(auth.epoch), bytes(auth.tag)
        msg.ClearField(AUTH_FIELD)
        key = keyring.get(key_id)
        if key is None:
            raise AuthError("unknown_key", f"key id {key_id[:64]!r} is not held")
        if key.alg != alg or alg != want_alg or key.role not in roles:
            raise AuthError("unknown_key", f"key {key_id} ({key.role}, {key.alg}) may not sign a "
                                           f"{msg.DESCRIPTOR.name} as {alg[:32]}")
        if len(tag) != TAG_BYTES[alg]:
            raise AuthError("bad_tag", f"tag of {len(tag)} bytes, expected {TAG_BYTES[alg]}")
        body = msg.SerializeToString(deterministic=True)
        if alg == ALG_HMAC:
            state = self._keyed(keyring, key, vid, type_name, bind, epoch).copy()
            state.update(body)
            if not hmac.compare_digest(state.digest()[: TAG_BYTES[ALG_HMAC]], tag):
                raise AuthError("bad_tag", f"{msg.DESCRIPTOR.name} tag does not verify on {bind}")
        else:
            assert key.public is not None
            try:
                key.public.verify(tag, auth_input(type_name, bind, key_id, alg, epoch, body))
            except InvalidSignature:
                raise AuthError("bad_tag", f"{msg.DESCRIPTOR.name} signature does not verify on {bind}") from None
        with self._lock:
            why = self.freshness.check((bind, key.role), epoch, int(h.seq), float(h.t_sim), int(h.t_wall_ns),
                                       repeatable=repeatable)
            verdict = self._verdicts.get((key.role, key_id))
            if verdict is None:
                if len(self._verdicts) >= MAX_CACHED_VERDICTS:
                    self._verdicts.clear()
                verdict = self._verdicts[(key.role, key_id)] = Verdict(key.role, key_id)
        if why is not None:
            raise AuthError("stale", f"{bind}: {why}")
        return verdict

    def _keyed(self, keyring: Keyring, key: Key, vid: str, type_name: str, bind: str, epoch: int) -> Any:
        """The vehicle's HMAC state after the stream's :func:`auth_input` prefix (cached per stream, LRU)."""
        ck = (key.id, vid, type_name, bind, epoch)
        with self._lock:
            got = self._prefixed.get(ck)
            if got is not None and got[0] is key:
                self._prefixed.move_to_end(ck)
                return got[1]
        keyed = hmac.new(keyring.hmac_key(key, vid), auth_input(type_name, bind, key.id, key.alg, epoch, b""),
                         hashlib.sha256)
        # the OpenSSL HMAC object the wrapper delegates to when it has one (the same copy/update/digest, without
        # the wrapper's Python frames: ~0.3 us per message); the wrapper itself otherwise
        state = getattr(keyed, "_hmac", None) or keyed
        with self._lock:
            self._prefixed[ck] = (key, state)
            self._prefixed.move_to_end(ck)
            while len(self._prefixed) > self._max_prefixed:
                self._prefixed.popitem(last=False)
        return state


#: Per message class: (full type name, algorithm, roles that may sign it, repeatable), from :data:`POLICY`.
_TYPES: dict[type[Message], tuple[str, str, frozenset[str], bool]] = {}
#: Distinct (role, key id) verdicts kept (a bound: key ids come from the key file, so there are a handful).
MAX_CACHED_VERDICTS: Final = 256


def _type_info(cls: type[Message]) -> tuple[str, str, frozenset[str], bool]:
    type_name = cls.DESCRIPTOR.full_name
    alg, roles = POLICY[type_name]
    info = _TYPES[cls] = (type_name, alg, roles, type_name in REPEATABLE)
    return info


# -- the service edge: settings, config, metrics ---------------------------------------------------

@dataclass(frozen=True, slots=True)
class AuthConfig:
    """What a process holds: its keyring (None = authentication off) and whether receivers require it."""

    keyring: Keyring | None
    require: bool

    @property
    def enabled(self) -> bool:
        return self.keyring is not None

    def signer(self, role: str) -> Signer | None:
        return Signer(self.keyring, role) if self.keyring is not None else None

    def verifier(self, max_streams: int) -> Verifier:
        return Verifier(self.keyring, require=self.require, max_streams=max_streams)


AUTH_OFF: Final = AuthConfig(None, False)


def load_auth(keys_file: Path | None = None, require_auth: bool | None = None,
              environ: Mapping[str, str] | None = None) -> AuthConfig:
    """The keyring (explicit file, ``$TOD_KEYS_FILE``, ``$TOD_KEYS``) and the require flag (default: keys given);
    :class:`~tod_common.keyring.KeyFileError` when the keys cannot be used or auth is required without keys."""
    ring = load_keyring(keys_file, environ)
    require = ring is not None if require_auth is None else require_auth
    if require and ring is None:
        raise KeyFileError("require_auth is set but no key file is configured (--keys-file, TOD_KEYS_FILE, TOD_KEYS)")
    return AuthConfig(ring, require)


def load_auth_or_exit(settings: AuthSettings, prog: str, logger: logging.Logger | None = None) -> AuthConfig:
    """:func:`load_auth` of a service's settings; a key file that cannot be used exits with status 2."""
    try:
        cfg = load_auth(settings.keys_file, settings.require_auth)
    except KeyFileError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    path = settings.keys_file or (Path(os.environ[ENV_FILE]) if os.environ.get(ENV_FILE) else None)
    warning = mode_warning(path) if path is not None else None
    if logger is not None:
        if warning:
            logger.warning("%s", warning)
        logger.info("message authentication %s%s", "on" if cfg.enabled else "off",
                    " (required)" if cfg.require else " (not required)" if cfg.enabled else "")
    return cfg


VERIFY_BUCKETS: Final = (5e-6, 1e-5, 2e-5, 5e-5, 1e-4, 2e-4, 5e-4, 1e-3, 5e-3)


@dataclass(slots=True)
class AuthTally:
    """Verify times and verified counts (by stream) that :meth:`AuthGate.check` deferred to
    :meth:`AuthGate.export` (failures are never deferred)."""

    seconds: list[float] = field(default_factory=list)
    verified: dict[str, int] = field(default_factory=dict)


class AuthGate:
    """A receiver's verification: the :class:`Verifier`, ``<prefix>_auth_failures_total{stream,reason}``,
    ``<prefix>_auth_verify_seconds`` and the rejection (reason ``auth``) in the service's RejectCounter.

    ``check(msg, stream)`` returns the :class:`Verdict` or raises :class:`AuthError` after counting it.
    """

    def __init__(self, cfg: AuthConfig, registry: CollectorRegistry, prefix: str, rejected: RejectCounter,
                 streams: Sequence[str], *, max_streams: int) -> None:
        self.cfg = cfg
        self.verifier = cfg.verifier(max_streams)
        self._rejected = rejected
        self.failures = Counter(f"{prefix}_auth_failures_total",
                                "Messages that failed authentication (rejected with reason auth), by stream and why",
                                ["stream", "reason"], registry=registry)
        self.verified = Counter(f"{prefix}_auth_verified_total", "Messages whose authenticator verified, by stream",
                                ["stream"], registry=registry)
        self.seconds = Histogram(f"{prefix}_auth_verify_seconds", "Time to verify one authenticator",
                                 buckets=VERIFY_BUCKETS, registry=registry)
        self._verified_by_stream: dict[str, Any] = {}  # the counter's children (a labels() lookup costs ~1 us)
        for stream in streams:
            self._verified_by_stream[stream] = self.verified.labels(stream=stream)
            for reason in REASONS:
                self.failures.labels(stream=stream, reason=reason)

    @property
    def enabled(self) -> bool:
        return self.cfg.enabled

    def check(self, msg: Message, stream: str, tally: AuthTally | None = None) -> Verdict:
        """The verdict (or :class:`AuthError`, counted at once). With a ``tally`` the verify time and the
        verified count are kept there until :meth:`export` (a receiver that exports its metrics per batch:
        ~1 us per message less than a histogram observation and a counter increment each)."""
        if not self.cfg.enabled:
            return UNAUTHENTICATED
        t0 = time.perf_counter()
        try:
            verdict = self.verifier.verify(msg, stream)
        except AuthError as exc:
            self.failures.labels(stream=stream, reason=exc.reason).inc()
            self._rejected.reject(REJECT_REASON, f"{stream}: {exc}")
            raise
        finally:
            if tally is None:
                self.seconds.observe(time.perf_counter() - t0)
            else:
                tally.seconds.append(time.perf_counter() - t0)
        if verdict.authenticated:
            if tally is not None:
                tally.verified[stream] = tally.verified.get(stream, 0) + 1
            else:
                child = self._verified_by_stream.get(stream)
                (child if child is not None else self.verified.labels(stream=stream)).inc()
        return verdict

    def export(self, tally: AuthTally) -> None:
        """Add what :meth:`check` kept in ``tally`` to the metrics (the same counts and buckets as without it)
        and empty it."""
        if tally.seconds:
            observe_many(self.seconds, tally.seconds)
            tally.seconds.clear()
        for stream, n in tally.verified.items():
            child = self._verified_by_stream.get(stream)
            (child if child is not None else self.verified.labels(stream=stream)).inc(n)
        tally.verified.clear()

    def failure_count(self, stream: str, reason: str) -> float:
        return float(self.failures.labels(stream=stream, reason=reason)._value.get())
