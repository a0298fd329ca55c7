"""Cyber-domain integrity checks (pure).

- Command integrity: the vehicle's echo of the command it executes must equal
  what the operator sent with that ``seq``. An attacker that rewrites the echo
  (stealth) defeats this check; the physics stage exists for that.
- Stream integrity: sequence gaps on a stream.
"""

from __future__ import annotations

from dataclasses import dataclass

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

    def on_sent(self, seq: int, sw: float, acc: float, brk: float) -> None:
        self._sent.add(seq, sw, acc, brk)

    def on_echo(self, t: float, seq: int, sw: float, acc: float, brk: float) -> MismatchEpisode | None:
        """Returns the episode when it opens, grows a new maximum, or closes; else None."""
        sent = self._sent.get(seq)
        unknown = False
        if sent is None:
            if not self._sent:
                return None  # not seen the operator stream yet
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
