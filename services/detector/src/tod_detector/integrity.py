"""Cyber-domain integrity checks (pure).

- Command integrity: the vehicle's echo of the command it executes must equal
  what the operator sent with that ``seq``. An attacker that rewrites the echo
  (stealth) defeats this check; the physics stage exists for that.
- Stream integrity: sequence gaps on a stream.
- Authentication failures: counted per vehicle in episodes (:class:`AuthFailures`), one alert each.
- Drivetrain configuration: pinned per vehicle (:class:`ConfigPin`); unknown or changed reports are episodes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from tod_detector.residual import SentRing

SENT_RING = 512
SW_TOLERANCE_DEG = 0.5
PEDAL_TOLERANCE_PCT = 0.5
CLEAR_AFTER_S = 1.0
UNKNOWN_SEQ_LIMIT = 5


@dataclass(frozen=True, slots=True)
class MismatchEpisode:
    episode: int
    t_start: float
    max_sw_dev_deg: float
    max_pedal_dev_pct: float
    samples: int
    unknown_seq: bool
    ended_at: float | None


class CommandIntegrity:
    def __init__(self) -> None:
        self._sent = SentRing(SENT_RING)
        self.episodes = 0
        self._open: MismatchEpisode | None = None
        self._last_bad_t = 0.0
        self._unknown = 0
        #: echoes of an unknown seq not counted because the detector had shed commands (``on_echo(shed=True)``)
        self.excused_unknown = 0

    @property
    def sent(self) -> SentRing:
        """The operator's recent commands (the core shares the ring with the vehicle's residual detector)."""
        return self._sent

    def on_sent(self, seq: int, sw: float, acc: float, brk: float) -> None:
        self._sent.add(seq, sw, acc, brk)

    def on_echo(self, t: float, seq: int, sw: float, acc: float, brk: float, *, shed: bool = False
                ) -> MismatchEpisode | None:
        """Returns the episode when it opens, grows a new maximum, or closes; else None.

        ``shed``: the detector itself dropped operator commands of this vehicle lately (overload): an echo of a
        seq never seen is then not evidence (counted in :attr:`excused_unknown`); a known seq is checked as ever."""
        sent = self._sent.get(seq)
        unknown = False
        if sent is None:
            if not self._sent:
                return None  # not seen the operator stream yet
            if shed:
                self.excused_unknown += 1
                return None
            self._unknown += 1
            if self._unknown < UNKNOWN_SEQ_LIMIT:
                return None
            unknown, sw_dev, pedal_dev = True, 0.0, 0.0
        else:
            self._unknown = 0
            sw_dev = abs(sw - sent.sw_deg)
            pedal_dev = max(abs(acc - sent.accel_pct), abs(brk - sent.brake_pct))
        bad = unknown or sw_dev > SW_TOLERANCE_DEG or pedal_dev > PEDAL_TOLERANCE_PCT
        ep = self._open
        if bad:
            self._last_bad_t = t
            if ep is None:
                self.episodes += 1
                self._open = MismatchEpisode(self.episodes, t, sw_dev, pedal_dev, 1, unknown, None)
                return self._open
            grew = sw_dev > ep.max_sw_dev_deg + 1.0 or pedal_dev > ep.max_pedal_dev_pct + 1.0
            self._open = MismatchEpisode(ep.episode, ep.t_start, max(ep.max_sw_dev_deg, sw_dev),
                                         max(ep.max_pedal_dev_pct, pedal_dev), ep.samples + 1,
                                         ep.unknown_seq or unknown, None)
            return self._open if grew else None
        if ep is not None and t - self._last_bad_t >= CLEAR_AFTER_S:
            self._open = None
            return MismatchEpisode(ep.episode, ep.t_start, ep.max_sw_dev_deg, ep.max_pedal_dev_pct,
                                   ep.samples, ep.unknown_seq, self._last_bad_t)
        return None


# -- message authentication failures ------------------------------------------------------------------------

#: An auth-failure episode of a vehicle resolves after this long without a failure (monotonic seconds).
AUTH_QUIET_S = 10.0
#: While failures continue, the firing alert is re-sent with its counts at most this often (monotonic s).
AUTH_UPDATE_S = 5.0
#: Distinct streams / reasons counted per episode (further ones are counted under "other"); their length.
AUTH_MAX_KEYS = 8
AUTH_KEY_LEN = 32


def _bump(d: dict[str, int], key: str, n: int) -> None:
    k = key[:AUTH_KEY_LEN] or "?"
    if k not in d and len(d) >= AUTH_MAX_KEYS - 1:  # the last slot is "other"
        k = "other"
    d[k] = d.get(k, 0) + n


@dataclass
class AuthEpisode:
    number: int
    t_first_mono: float
    t_last_mono: float
    t_start_sim: float
    t_wall_ns: int  # estimated wall time of the first failure
    failures: int = 0
    by_stream: dict[str, int] = field(default_factory=dict)
    by_reason: dict[str, int] = field(default_factory=dict)
    announced: bool = False  # its firing alert was returned
    t_emit_mono: float = 0.0  # when the alert was last returned
    failures_emitted: int = 0


class AuthFailures:
    """One vehicle's authentication failures: at most one open episode, bounded counts (pure)."""

    def __init__(self) -> None:
        self.total = 0
        self.episodes = 0
        self.open: AuthEpisode | None = None

    def record(self, stream: str, reason: str, now_mono: float, t_sim: float, t_wall_ns: int, n: int = 1
               ) -> tuple[AuthEpisode | None, AuthEpisode]:
        """Count ``n`` failures; returns (the episode closed by a quiet period before them, the open one)."""
        closed = None
        ep = self.open
        if ep is not None and now_mono - ep.t_last_mono > AUTH_QUIET_S:
            closed, ep = ep, None
        if ep is None:
            self.episodes += 1
            ep = self.open = AuthEpisode(self.episodes, now_mono, now_mono, t_sim, t_wall_ns)
        self.total += n
        ep.failures += n
        ep.t_last_mono = max(ep.t_last_mono, now_mono)
        _bump(ep.by_stream, stream, n)
        _bump(ep.by_reason, reason, n)
        return closed, ep

    def due(self, ep: AuthEpisode, now_mono: float) -> bool:
        """Whether the open episode's alert should be (re)sent now: first time, or grown after AUTH_UPDATE_S."""
        return not ep.announced or (ep.failures > ep.failures_emitted and now_mono - ep.t_emit_mono >= AUTH_UPDATE_S)

    def quiet(self, now_mono: float) -> AuthEpisode | None:
        """The open episode, closed, when no failure came for AUTH_QUIET_S; else None."""
        ep = self.open
        if ep is not None and now_mono - ep.t_last_mono > AUTH_QUIET_S:
            self.open = None
            return ep
        return None


# -- drivetrain configuration ---------------------------------------------------------------------------

#: An unknown_config / config_change episode resolves after this long of conforming reports (sim seconds).
CONFIG_QUIET_S = 5.0


@dataclass
class ConfigEpisode:
    number: int
    t_start: float
    t_last: float
    samples: int
    reported: str  # the last offending report (a config name, or "unknown (<number>)")
    announced: bool = False


@dataclass
class ConfigPin:
    """The vehicle's drivetrain as the detector pins it (pure).

    The first known config reported is pinned; one reported in authenticated telemetry replaces a pin taken
    from unauthenticated telemetry (auth off, or a permissive mode), never the other way round. A report of
    an unknown config opens an ``unknown`` episode, a known one other than the pin a ``change`` episode; an
    episode closes after CONFIG_QUIET_S of reports that conform to the pin."""

    pinned: str | None = None
    authenticated: bool = False
    repinned_from: str | None = None
    unknown: ConfigEpisode | None = None
    change: ConfigEpisode | None = None
    episodes: int = 0

    def observe(self, reported: str | None, label: str, authenticated: bool, t_sim: float
                ) -> list[tuple[str, ConfigEpisode, bool]]:
        """``reported``: a known config name, or None when unknown (``label`` describes it).

        Returns the episodes that opened or closed on this sample: (``"unknown"|"change"``, episode, closed)."""
        out: list[tuple[str, ConfigEpisode, bool]] = []
        if reported is not None:
            if self.pinned is None:
                self.pinned, self.authenticated = reported, authenticated
            elif reported != self.pinned and authenticated and not self.authenticated:
                self.repinned_from, self.pinned, self.authenticated = self.pinned, reported, True
            elif reported == self.pinned and authenticated:
                self.authenticated = True
        unknown_now = reported is None
        change_now = reported is not None and reported != self.pinned
        for which, now_bad in (("unknown", unknown_now), ("change", change_now)):
            ep: ConfigEpisode | None = getattr(self, which)
            if now_bad:
                if ep is None:
                    self.episodes += 1
                    ep = ConfigEpisode(self.episodes, t_sim, t_sim, 0, label)
                    setattr(self, which, ep)
                    out.append((which, ep, False))
                ep.t_last, ep.samples, ep.reported = max(ep.t_last, t_sim), ep.samples + 1, label
            elif ep is not None and t_sim - ep.t_last > CONFIG_QUIET_S:
                setattr(self, which, None)
                out.append((which, ep, True))
        return out
