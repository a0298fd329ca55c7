"""The attack model (pure): ``alpha_hat = f(alpha, epsilon, window of opportunity)``.

This module is the single implementation of the FDI attack model of the paper
("Attack Model for Last-Mile Delivery"): the relay applies it live and the
evaluation code imports it to build attack sets. It has no clock, no I/O and
no global state; everything is a function of the samples it is fed.

Units and signs: ``alpha`` is the operator's steering wheel angle in degrees,
left positive (as in the dataset). ``eps`` is :attr:`AttackSpec.magnitude_deg`.
``tau = t_sim - t_start`` is the time since the attack was triggered, on the
simulation clock. The *window of opportunity* is ``0 <= tau < duration_s``.

Profiles (inside the window; outside it the output is exactly ``alpha``)::

    pulse          alpha + eps                      (the paper's rectangular pulse)
    bias           alpha + eps * onset(tau)         (0.5 s raised-cosine onset, then held)
    ramp           alpha + eps * tau / duration
    sine           alpha + eps * sin(2 pi tau / period_s)
    freeze         alpha(t_start)                   (the value at the trigger, held)
    maneuver_swap  -dir * |eps| * envelope(tau)     (ignores alpha: a clean wrong turn)
    custom         alpha + interp(waveform, tau)    (piecewise linear, 0 outside its span)

and the result is clamped to the steering lock, +/-540 deg.

``maneuver_swap``: ``dir = sign(alpha)`` at the trigger sample, so the output
steers the opposite way of the turn the operator is starting. When the operator
is (nearly) straight at the trigger (``|alpha| < 1 deg``) there is no turn to
swap and ``sign(eps)`` gives the direction instead (left for ``eps >= 0``).
``envelope`` rises with a raised cosine over ``min(1 s, duration/2)``, holds
at 1, and falls with a raised cosine over the same time to reach 0 at the end
of the window.

Triggers (when an armed attack becomes active; the triggering sample is the
first one modified, ``t_start`` is its ``t_sim``):

- ``now``: the first command after arming.
- ``at_time``: the first command with ``t_sim >= trigger.t_sim``.
- ``turn_start``: the operator starts a turn: ``|alpha|`` rises to or above
  ``trigger.turn_threshold_deg`` (60 deg) after having been below
  ``trigger.straight_threshold_deg`` (20 deg). An attack armed in the middle
  of a turn therefore waits for the *next* turn.
- ``mid_turn``: after a turn start (as above), the first sample at which
  ``|alpha|`` has passed its peak, i.e. is at least ``trigger.peak_drop_frac``
  (5 %) below the running maximum of ``|alpha|`` since the turn start. This is
  approximately the middle of the turn (the paper's "moment when the steering
  angle begins its reduction").

For ``turn_start`` and ``mid_turn`` an optional ``trigger.t_sim`` gates the
search: samples before it are ignored (useful to target a given intersection).

Direction (:attr:`AttackSpec.direction`), resolved once, at the trigger sample,
from the turn the relay sees there: ``turn = sign(alpha)`` of the operator's
steering at the trigger (left +1, right -1)::

    absolute   eps and the waveform offsets as written (the default)
    with       eps * turn, offsets * turn      (positive = further into the turn)
    oppose     -eps * turn, -offsets * turn    (positive = against the turn)

so one spec reads "200 deg against the turn" for left and right turns alike
(``magnitude_deg`` must then be >= 0). The turn is what the operator is
steering at that instant, not the route's intended maneuver (the relay does not
know the route): a U-turn that swings out to the right first is "turning
right" while it swings out. When the operator is (nearly) straight at the
trigger (``|alpha| < 1 deg``) there is no turn and the attack applies as
written. ``maneuver_swap`` always opposes the turn (``oppose`` is accepted as a
synonym, ``with`` is rejected); ``freeze`` has no sign (only ``absolute``).
"""

from __future__ import annotations

import bisect
import math
import re
from dataclasses import dataclass
from enum import StrEnum
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator

from tod_common.maneuver import TurnStart
from tod_proto.keys import RESERVED_VEHICLE_IDS

#: Steering lock: the delivered command is clamped to +/- this many degrees.
STEERING_LOCK_DEG = 540.0
#: Largest accepted |magnitude_deg| and |waveform offset|.
MAX_MAGNITUDE_DEG = 1080.0
#: Longest accepted attack window.
MAX_DURATION_S = 600.0
#: Raised-cosine onset of the ``bias`` profile.
BIAS_ONSET_S = 0.5
#: Raised-cosine ramps of the ``maneuver_swap`` envelope (shortened to duration/2).
SWAP_RAMP_S = 1.0
#: Below this |alpha| at the trigger, ``maneuver_swap`` takes its direction from eps.
SWAP_STRAIGHT_DEG = 1.0
#: Tolerance on the end of the window, so that 10 Hz sample times computed in
#: floating point (``k * 0.1``) give exactly ``duration * 10`` modified samples.
WINDOW_EPS_S = 1e-9
MAX_WAVEFORM_POINTS = 1000

ID_PATTERN = r"^[A-Za-z0-9_-]{1,64}$"
_ID_RE = re.compile(ID_PATTERN)

Profile = Literal["pulse", "ramp", "sine", "bias", "freeze", "maneuver_swap", "custom"]
TriggerKind = Literal["now", "at_time", "turn_start", "mid_turn"]
Direction = Literal["absolute", "with", "oppose"]
PROFILES: tuple[Profile, ...] = ("pulse", "ramp", "sine", "bias", "freeze", "maneuver_swap", "custom")

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
WaveformPoint = tuple[
    Annotated[float, Field(allow_inf_nan=False, ge=0.0, le=MAX_DURATION_S)],
    Annotated[float, Field(allow_inf_nan=False, ge=-MAX_MAGNITUDE_DEG, le=MAX_MAGNITUDE_DEG)],
]


def valid_id(value: str) -> bool:
    """True when ``value`` is a safe identifier (``[A-Za-z0-9_-]{1,64}``)."""
    return bool(_ID_RE.fullmatch(value))


class Trigger(BaseModel):
    """When an armed attack becomes active (see the module docstring)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    kind: TriggerKind = "now"
    #: ``at_time``: required, the sim time to trigger at. ``turn_start``/``mid_turn``:
    #: optional, ignore samples before it. ``now``: must be absent.
    t_sim: float | None = Field(default=None, validate_default=True, allow_inf_nan=False, ge=0.0)
    turn_threshold_deg: float = Field(default=60.0, gt=0.0, le=STEERING_LOCK_DEG, allow_inf_nan=False)
    straight_threshold_deg: float = Field(default=20.0, ge=0.0, le=STEERING_LOCK_DEG, allow_inf_nan=False)
    peak_drop_frac: float = Field(default=0.05, gt=0.0, lt=1.0, allow_inf_nan=False)

    @field_validator("t_sim")
    @classmethod
    def _t_sim_matches_kind(cls, v: float | None, info: ValidationInfo) -> float | None:
        kind = info.data.get("kind")
        if kind == "at_time" and v is None:
            raise ValueError("t_sim is required when trigger kind is 'at_time'")
        if kind == "now" and v is not None:
            raise ValueError("t_sim is not used with trigger kind 'now' (use 'at_time')")
        return v

    @field_validator("straight_threshold_deg")
    @classmethod
    def _straight_below_turn(cls, v: float, info: ValidationInfo) -> float:
        turn = info.data.get("turn_threshold_deg")
        if turn is not None and v >= turn:
            raise ValueError("straight_threshold_deg must be below turn_threshold_deg")
        return v


class AttackSpec(BaseModel):
    """One FDI attack on the steering command of one vehicle (the public JSON schema).

    Used as the REST body, the Zenoh control payload and the ``tod eval
    --attacks`` file format. Invalid input raises :class:`pydantic.ValidationError`
    whose ``loc`` names the offending field.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    #: Assigned by the controller (``atk-<n>``) when absent.
    id: str | None = Field(default=None, pattern=ID_PATTERN)
    vehicle_id: str = Field(pattern=ID_PATTERN)
    profile: Profile
    #: eps in degrees (unused by ``freeze`` and ``custom``).
    magnitude_deg: float = Field(default=0.0, allow_inf_nan=False, ge=-MAX_MAGNITUDE_DEG, le=MAX_MAGNITUDE_DEG)
    #: Length of the window of opportunity on the sim clock (the paper uses 2 s).
    duration_s: float = Field(default=2.0, allow_inf_nan=False, gt=0.0, le=MAX_DURATION_S)
    trigger: Trigger = Field(default_factory=Trigger)
    #: ``sine`` only (required there): period in seconds.
    period_s: float | None = Field(default=None, validate_default=True, allow_inf_nan=False, gt=0.0, le=MAX_DURATION_S)
    #: ``custom`` only (required there): (t_rel_s, offset_deg) points, t strictly increasing.
    waveform: list[WaveformPoint] | None = Field(
        default=None, validate_default=True, min_length=2, max_length=MAX_WAVEFORM_POINTS
    )
    #: Also rewrite the telemetry so that only physics can reveal the attack.
    stealth: bool = False
    #: Sign of eps relative to the turn seen at the trigger (see the module docstring).
    direction: Direction = "absolute"

    @field_validator("vehicle_id")
    @classmethod
    def _not_reserved(cls, v: str) -> str:
        if v in RESERVED_VEHICLE_IDS:
            raise ValueError(f"vehicle id {v!r} is reserved (tod/{v}/** is a service namespace)")
        return v

    @field_validator("period_s")
    @classmethod
    def _period_for_sine(cls, v: float | None, info: ValidationInfo) -> float | None:
        profile = info.data.get("profile")
        if profile == "sine" and v is None:
            raise ValueError("period_s is required for profile 'sine'")
        if profile is not None and profile != "sine" and v is not None:
            raise ValueError("period_s is only used by profile 'sine'")
        return v

    @field_validator("waveform")
    @classmethod
    def _waveform_for_custom(
        cls, v: list[tuple[float, float]] | None, info: ValidationInfo
    ) -> list[tuple[float, float]] | None:
        profile = info.data.get("profile")
        if profile == "custom" and v is None:
            raise ValueError("waveform is required for profile 'custom'")
        if profile is not None and profile != "custom" and v is not None:
            raise ValueError("waveform is only used by profile 'custom'")
        if v is not None:
            for i in range(1, len(v)):
                if not v[i][0] > v[i - 1][0]:
                    raise ValueError(f"waveform t_rel_s must be strictly increasing (point {i})")
        return v

    @field_validator("direction")
    @classmethod
    def _direction_fits_profile(cls, v: Direction, info: ValidationInfo) -> Direction:
        if v == "absolute":
            return v
        profile = info.data.get("profile")
        if profile == "freeze":
            raise ValueError("direction is not used by profile 'freeze' (it holds the operator's own value)")
        if profile == "maneuver_swap" and v == "with":
            raise ValueError("profile 'maneuver_swap' always opposes the turn: use direction 'oppose' or 'absolute'")
        magnitude = info.data.get("magnitude_deg")
        if magnitude is not None and magnitude < 0.0:
            raise ValueError(f"magnitude_deg must be >= 0 with direction {v!r}: the sign comes from the turn")
        return v

    def with_id(self, attack_id: str) -> AttackSpec:
        """A copy carrying ``attack_id`` (validated)."""
        if not valid_id(attack_id):
            raise ValueError(f"invalid attack id {attack_id!r}")
        return self.model_copy(update={"id": attack_id})


class AttackState(StrEnum):
    ARMED = "armed"
    ACTIVE = "active"
    #: The window ran to its end.
    DONE = "done"
    #: Cancelled by the controller before the end of its window.
    STOPPED = "stopped"


@dataclass(frozen=True, slots=True)
class Applied:
    """Result of one command through an attack."""

    alpha_hat_deg: float
    #: True when the sample fell inside the window of opportunity (it is ground truth
    #: "attacked", even when the value happens to equal alpha, e.g. freeze at tau=0).
    active: bool


def raised_cosine(x: float) -> float:
    """0 at x<=0, 1 at x>=1, smooth half-cosine in between."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    return 0.5 * (1.0 - math.cos(math.pi * x))


def swap_envelope(tau: float, duration: float) -> float:
    """Raised-cosine up over ``r``, hold, raised-cosine down over ``r`` to 0 at the end."""
    r = min(SWAP_RAMP_S, duration / 2.0)
    return min(raised_cosine(tau / r), raised_cosine((duration - tau) / r))


def interp_waveform(points: list[tuple[float, float]], tau: float, ts: list[float] | None = None) -> float:
    """Piecewise-linear interpolation of ``points`` at ``tau``; 0 outside their span.

    ``ts`` may pass the precomputed times ``[p[0] for p in points]``.
    """
    if tau < points[0][0] or tau > points[-1][0]:
        return 0.0
    if ts is None:
        ts = [p[0] for p in points]
    i = bisect.bisect_right(ts, tau)
    if i >= len(points):
        return points[-1][1]
    (ta, ya), (tb, yb) = points[i - 1], points[i]
    return ya + (yb - ya) * (tau - ta) / (tb - ta)


def clamp_lock(alpha_deg: float) -> float:
    return max(-STEERING_LOCK_DEG, min(STEERING_LOCK_DEG, alpha_deg))


class _TriggerDetector:
    """Decides, sample by sample, whether an armed attack fires now. The turn start is
    :class:`tod_common.maneuver.TurnStart` (the one rule, shared with the detector)."""

    __slots__ = ("_in_turn", "_peak", "_trig", "_turn_start")

    def __init__(self, trig: Trigger) -> None:
        self._trig = trig
        self._turn_start = TurnStart(trig.straight_threshold_deg, trig.turn_threshold_deg)
        self._in_turn = False
        self._peak = 0.0

    def fires(self, t_sim: float, alpha_deg: float) -> bool:
        trig = self._trig
        if trig.kind == "now":
            return True
        if trig.kind == "at_time":
            assert trig.t_sim is not None  # enforced by validation
            return t_sim >= trig.t_sim
        if trig.t_sim is not None and t_sim < trig.t_sim:
            return False
        mag = abs(alpha_deg)
        if not self._in_turn:
            if not self._turn_start.update(alpha_deg):
                return False
            if trig.kind == "turn_start":
                return True
            self._in_turn = True
            self._peak = mag
            return False
        # mid_turn, in a turn: wait until |alpha| has passed its peak.
        if mag > self._peak:
            self._peak = mag
            return False
        return mag <= (1.0 - trig.peak_drop_frac) * self._peak


class AttackEngine:
    """One armed attack as a deterministic state machine: armed -> active -> done
    (or -> stopped when cancelled).

    Feed it every command of its vehicle, in order, with :meth:`apply`. It has
    no clock: ``t_start``/``t_end`` are sim times taken from the samples.
    """

    __slots__ = (
        "_alpha0",
        "_detector",
        "_last_t",
        "_sign",
        "_swap_dir",
        "_wave_ts",
        "samples_modified",
        "spec",
        "state",
        "t_end",
        "t_start",
    )

    def __init__(self, spec: AttackSpec) -> None:
        self.spec = spec
        self.state = AttackState.ARMED
        #: Sim time of the triggering sample (None while armed).
        self.t_start: float | None = None
        #: End of the window ``t_start + duration_s``; the last seen t_sim when stopped early.
        self.t_end: float | None = None
        self.samples_modified = 0
        self._detector = _TriggerDetector(spec.trigger)
        self._alpha0 = 0.0
        self._swap_dir = 1.0
        self._sign = 1.0
        self._last_t: float | None = None
        self._wave_ts = [p[0] for p in spec.waveform] if spec.waveform is not None else []

    @property
    def id(self) -> str | None:
        return self.spec.id

    @property
    def sign(self) -> float:
        """The factor applied to eps and the waveform offsets (1.0 until triggered; see ``direction``)."""
        return self._sign

    @property
    def finished(self) -> bool:
        return self.state in (AttackState.DONE, AttackState.STOPPED)

    def stop(self) -> None:
        """Cancel: no further sample is modified. A finished attack keeps its state."""
        if self.finished:
            return
        if self.state is AttackState.ACTIVE and self._last_t is not None and self.t_end is not None:
            self.t_end = min(self.t_end, self._last_t)
        self.state = AttackState.STOPPED

    def apply(self, t_sim: float, alpha_deg: float) -> Applied:
        """Return the delivered steering angle for the operator's ``alpha_deg`` at ``t_sim``."""
        if self.finished or not (math.isfinite(t_sim) and math.isfinite(alpha_deg)):
            return Applied(alpha_deg, False)
        if self.state is AttackState.ARMED:
            if not self._detector.fires(t_sim, alpha_deg):
                return Applied(alpha_deg, False)
            self._trigger(t_sim, alpha_deg)
        assert self.t_start is not None
        tau = t_sim - self.t_start
        if tau < 0.0:  # out-of-order or a sim reset: never modify outside the window
            return Applied(alpha_deg, False)
        if tau >= self.spec.duration_s - WINDOW_EPS_S:
            self.state = AttackState.DONE
            return Applied(alpha_deg, False)
        self._last_t = t_sim
        self.samples_modified += 1
        return Applied(clamp_lock(self._profile(tau, alpha_deg)), True)

    def _trigger(self, t_sim: float, alpha_deg: float) -> None:
        self.state = AttackState.ACTIVE
        self.t_start = t_sim
        self.t_end = t_sim + self.spec.duration_s
        self._alpha0 = alpha_deg
        if abs(alpha_deg) >= SWAP_STRAIGHT_DEG:
            self._swap_dir = 1.0 if alpha_deg > 0.0 else -1.0
        else:
            self._swap_dir = -1.0 if self.spec.magnitude_deg >= 0.0 else 1.0
        turning = abs(alpha_deg) >= SWAP_STRAIGHT_DEG
        if self.spec.direction == "with" and turning:
            self._sign = self._swap_dir
        elif self.spec.direction == "oppose" and turning:
            self._sign = -self._swap_dir

    def _profile(self, tau: float, alpha: float) -> float:
        s = self.spec
        eps = s.magnitude_deg * self._sign
        p = s.profile
        if p == "pulse":
            return alpha + eps
        if p == "bias":
            return alpha + eps * raised_cosine(tau / BIAS_ONSET_S)
        if p == "ramp":
            return alpha + eps * tau / s.duration_s
        if p == "sine":
            assert s.period_s is not None
            return alpha + eps * math.sin(2.0 * math.pi * tau / s.period_s)
        if p == "freeze":
            return self._alpha0
        if p == "maneuver_swap":
            return -self._swap_dir * abs(eps) * swap_envelope(tau, s.duration_s)
        assert s.waveform is not None
        return alpha + self._sign * interp_waveform(s.waveform, tau, self._wave_ts)


def apply_to_series(spec: AttackSpec, t_sim: list[float], alpha_deg: list[float]) -> tuple[list[float], list[bool]]:
    """Run one attack over a whole command series (offline use, e.g. building attack sets)."""
    if len(t_sim) != len(alpha_deg):
        raise ValueError("t_sim and alpha_deg must have the same length")
    engine = AttackEngine(spec)
    out: list[float] = []
    act: list[bool] = []
    for t, a in zip(t_sim, alpha_deg, strict=True):
        r = engine.apply(t, a)
        out.append(r.alpha_hat_deg)
        act.append(r.active)
    return out, act
