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
    drift          alpha + sign(eps) * min(|eps|, r * tau, r * (duration - tau))

and the result is clamped to the steering lock, +/-540 deg.

``drift`` is a slow bias shaped to stay under a rate: the offset grows at
``r = max_rate_deg_s`` (default 2 deg/s) up to ``|eps|``, is held, and returns
to 0 at the same rate by the end of the window, so ``|d offset / dt| <= r`` at
every sample, the window's edges included (no step anywhere; when
``|eps| > r * duration / 2`` the plateau is never reached and the offset peaks
at ``r * duration / 2``). Against a residual detector it is the attacker that
hides in the model error: a CUSUM or a windowed chi-square with a drift term
``k`` sees a residual that never jumps, and a detector that tracks a slowly
varying steering offset (or re-fits its model online) absorbs it.

Channels (:attr:`AttackSpec.channel`): the profile acts on one field of the
command. ``steering`` (the default, everything above) or a pedal,
``accelerator`` or ``brake``: then ``alpha`` above reads as the operator's
pedal position in percent, ``eps`` is :attr:`AttackSpec.magnitude_pct`
(``magnitude_deg`` must be 0), the waveform offsets are percent, ``drift``'s
rate is ``max_rate_pct_s`` (default 1 %/s), ``freeze`` holds the pedal, and the
result is clamped to [0, 100] %. ``maneuver_swap`` (a wrong turn) and
``direction`` other than ``absolute`` (relative to the steering turn) are for
the steering only. The triggers always watch the operator's steering (a brake
attack can fire at the start of a turn).

Adaptive profiles: ``health_spoof``, ``config_spoof``, ``replay`` and
``context_forge`` carry an FDI on the channel, :attr:`AttackSpec.carrier`
(one of the waveforms above, default ``pulse``, with the same fields), and
while it is active (``t_start <= t_sim < t_end + spoof_hold_s``) the relay also
forges what the detector relies on to excuse or check it:

    health_spoof   telemetry health := DEGRADED, + ``spoof_fault`` in faults (trying to get alerts suppressed)
    config_spoof   telemetry drivetrain config := ``spoof_config`` (unknown, another one, ...)
    replay         telemetry := clean telemetry of the same vehicle recorded before the trigger,
                   with the live header (seq, t_sim, t_wall_ns), echo and commands_received
    context_forge  a forged ContextEvent (``forge_kind`` around the vehicle, ``forge_radius_m``) published
                   once on ``tod/<v>/context``

(see :mod:`tod_mitm_proxy.adaptive` for exactly what each rewrites).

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
The rules of a profile apply equally to it as a carrier.
"""

from __future__ import annotations

import bisect
import math
import re
from dataclasses import dataclass
from enum import StrEnum
from typing import Annotated, Any, Literal, NamedTuple

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    SerializerFunctionWrapHandler,
    ValidationInfo,
    field_validator,
    model_serializer,
)

from tod_common.maneuver import TurnStart
from tod_proto.keys import RESERVED_VEHICLE_IDS

#: Steering lock: the delivered command is clamped to +/- this many degrees.
STEERING_LOCK_DEG = 540.0
#: Largest accepted |magnitude_deg| and |waveform offset| (steering).
MAX_MAGNITUDE_DEG = 1080.0
#: Pedals: the delivered position is clamped to [0, PEDAL_MAX_PCT]; |magnitude_pct| and pedal offsets up to it.
PEDAL_MAX_PCT = 100.0
#: Longest accepted attack window (and ``spoof_hold_s``).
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
#: ``drift``: default rate caps when ``max_rate_deg_s`` / ``max_rate_pct_s`` are absent, and their upper bounds.
DEFAULT_DRIFT_RATE_DEG_S = 2.0
DEFAULT_DRIFT_RATE_PCT_S = 1.0
MAX_RATE_DEG_S = 1080.0
MAX_RATE_PCT_S = 1000.0
#: ``context_forge``: default and largest radius of the forged event (the codec's ContextEvent bound).
DEFAULT_FORGE_RADIUS_M = 150.0
MAX_FORGE_RADIUS_M = 50_000.0

ID_PATTERN = r"^[A-Za-z0-9_-]{1,64}$"
_ID_RE = re.compile(ID_PATTERN)
#: ``spoof_fault``: a fault code as vehicles report them.
FAULT_PATTERN = r"^[a-z0-9_.-]{1,64}$"

Profile = Literal[
    "pulse", "ramp", "sine", "bias", "freeze", "maneuver_swap", "custom", "drift",
    "health_spoof", "config_spoof", "replay", "context_forge",
]
#: The FDI waveforms: a profile, or the ``carrier`` of an adaptive profile.
Shape = Literal["pulse", "ramp", "sine", "bias", "freeze", "maneuver_swap", "custom", "drift"]
Channel = Literal["steering", "accelerator", "brake"]
TriggerKind = Literal["now", "at_time", "turn_start", "mid_turn"]
Direction = Literal["absolute", "with", "oppose"]
SpoofConfig = Literal["unknown", "unspecified", "ev1", "ev2", "ev4", "other"]
ForgeKind = Literal["weather", "road_closure", "detour", "emergency_vehicle"]
PROFILES: tuple[Profile, ...] = (
    "pulse", "ramp", "sine", "bias", "freeze", "maneuver_swap", "custom", "drift",
    "health_spoof", "config_spoof", "replay", "context_forge",
)
SHAPES: tuple[Shape, ...] = ("pulse", "ramp", "sine", "bias", "freeze", "maneuver_swap", "custom", "drift")
#: The adaptive profiles: an FDI ``carrier`` on the channel plus a telemetry / context spoof while it is active.
SPOOF_PROFILES: tuple[Profile, ...] = ("health_spoof", "config_spoof", "replay", "context_forge")
CHANNELS: tuple[Channel, ...] = ("steering", "accelerator", "brake")
PEDAL_CHANNELS: tuple[Channel, ...] = ("accelerator", "brake")
SPOOF_CONFIGS: tuple[SpoofConfig, ...] = ("unknown", "unspecified", "ev1", "ev2", "ev4", "other")
FORGE_KINDS: tuple[ForgeKind, ...] = ("weather", "road_closure", "detour", "emergency_vehicle")
#: ``health_spoof``: the fault added when ``spoof_fault`` is absent (one that would explain the channel's anomaly).
DEFAULT_FAULTS: dict[Channel, str] = {
    "steering": "steering_actuator_degraded",
    "accelerator": "drive_torque_limited",
    "brake": "brake_pressure_low",
}
#: The fields of the adaptive attacker, left out of the JSON dump when at these defaults (so the JSON of
#: every attack that does not use them is what it was before they existed).
ADAPTIVE_DEFAULTS: dict[str, Any] = {
    "channel": "steering", "carrier": None, "magnitude_pct": 0.0, "max_rate_deg_s": None, "max_rate_pct_s": None,
    "spoof_hold_s": None, "spoof_fault": None, "spoof_config": None, "forge_kind": None, "forge_radius_m": None,
}

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
WaveformPoint = tuple[
    Annotated[float, Field(allow_inf_nan=False, ge=0.0, le=MAX_DURATION_S)],
    Annotated[float, Field(allow_inf_nan=False, ge=-MAX_MAGNITUDE_DEG, le=MAX_MAGNITUDE_DEG)],
]


def valid_id(value: str) -> bool:
    """True when ``value`` is a safe identifier (``[A-Za-z0-9_-]{1,64}``)."""
    return bool(_ID_RE.fullmatch(value))


def shape_of(profile: str | None, carrier: str | None) -> str | None:
    """The waveform a spec applies: its carrier (default ``pulse``) for an adaptive profile, else the profile."""
    if profile in SPOOF_PROFILES:
        return carrier or "pulse"
    return profile


def _what(profile: str | None, shape: str) -> str:
    return f"carrier {shape!r}" if profile in SPOOF_PROFILES else f"profile {shape!r}"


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
    """One FDI attack on one command channel of one vehicle (the public JSON schema).

    Used as the REST body, the Zenoh control payload and the ``tod eval
    --attacks`` file format. Invalid input raises :class:`pydantic.ValidationError`
    whose ``loc`` names the offending field. The fields of the adaptive attacker
    (:data:`ADAPTIVE_DEFAULTS`) are left out of the JSON dump when at their default.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    #: Assigned by the controller (``atk-<n>``) when absent.
    id: str | None = Field(default=None, pattern=ID_PATTERN)
    vehicle_id: str = Field(pattern=ID_PATTERN)
    profile: Profile
    #: The command field attacked: the steering wheel angle (deg) or a pedal (percent).
    channel: Channel = "steering"
    #: Adaptive profiles only: the FDI waveform they carry on the channel (default ``pulse``).
    carrier: Shape | None = None
    #: eps in degrees on the steering channel (unused by ``freeze`` and ``custom``; 0 on the pedal channels).
    magnitude_deg: float = Field(default=0.0, allow_inf_nan=False, ge=-MAX_MAGNITUDE_DEG, le=MAX_MAGNITUDE_DEG)
    #: eps in percent on the pedal channels (0 on the steering channel).
    magnitude_pct: float = Field(default=0.0, allow_inf_nan=False, ge=-PEDAL_MAX_PCT, le=PEDAL_MAX_PCT)
    #: Length of the window of opportunity on the sim clock (the paper uses 2 s).
    duration_s: float = Field(default=2.0, allow_inf_nan=False, gt=0.0, le=MAX_DURATION_S)
    trigger: Trigger = Field(default_factory=Trigger)
    #: ``sine`` waveform only (required there): period in seconds.
    period_s: float | None = Field(default=None, validate_default=True, allow_inf_nan=False, gt=0.0, le=MAX_DURATION_S)
    #: ``custom`` waveform only (required there): (t_rel_s, offset) points, t strictly increasing; the
    #: offsets are in the channel's unit (deg, or percent on a pedal channel).
    waveform: list[WaveformPoint] | None = Field(
        default=None, validate_default=True, min_length=2, max_length=MAX_WAVEFORM_POINTS
    )
    #: ``drift`` waveform on the steering: the rate cap in deg/s (absent: 2).
    max_rate_deg_s: float | None = Field(default=None, allow_inf_nan=False, gt=0.0, le=MAX_RATE_DEG_S)
    #: ``drift`` waveform on a pedal: the rate cap in %/s (absent: 1).
    max_rate_pct_s: float | None = Field(default=None, allow_inf_nan=False, gt=0.0, le=MAX_RATE_PCT_S)
    #: Also rewrite the telemetry so that only physics can reveal the attack (the channel's echo and feedback).
    stealth: bool = False
    #: Sign of eps relative to the turn seen at the trigger (see the module docstring; steering only).
    direction: Direction = "absolute"
    #: Adaptive profiles only: keep the telemetry / context spoof this long after the window (absent or 0: none).
    spoof_hold_s: float | None = Field(default=None, allow_inf_nan=False, ge=0.0, le=MAX_DURATION_S)
    #: ``health_spoof`` only: the fault added to the telemetry (absent: :data:`DEFAULT_FAULTS` of the channel).
    spoof_fault: str | None = Field(default=None, pattern=FAULT_PATTERN)
    #: ``config_spoof`` only: the drivetrain config the telemetry reports (absent: ``unknown``).
    spoof_config: SpoofConfig | None = None
    #: ``context_forge`` only: the kind of the forged ContextEvent (absent: ``weather``).
    forge_kind: ForgeKind | None = None
    #: ``context_forge`` only: its radius around the vehicle in m (absent: 150).
    forge_radius_m: float | None = Field(default=None, allow_inf_nan=False, gt=0.0, le=MAX_FORGE_RADIUS_M)

    @model_serializer(mode="wrap")
    def _omit_adaptive_defaults(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        data: dict[str, Any] = handler(self)
        for name, default in ADAPTIVE_DEFAULTS.items():
            if name in data and data[name] == default and type(data[name]) is type(default):
                del data[name]
        return data

    @field_validator("vehicle_id")
    @classmethod
    def _not_reserved(cls, v: str) -> str:
        if v in RESERVED_VEHICLE_IDS:
            raise ValueError(f"vehicle id {v!r} is reserved (tod/{v}/** is a service namespace)")
        return v

    @field_validator("channel")
    @classmethod
    def _channel_fits_profile(cls, v: Channel, info: ValidationInfo) -> Channel:
        if v != "steering" and info.data.get("profile") == "maneuver_swap":
            raise ValueError(f"profile 'maneuver_swap' forces a wrong turn: channel 'steering' only, not {v!r}")
        return v

    @field_validator("carrier")
    @classmethod
    def _carrier_for_adaptive(cls, v: Shape | None, info: ValidationInfo) -> Shape | None:
        if v is None:
            return v
        profile = info.data.get("profile")
        if profile is not None and profile not in SPOOF_PROFILES:
            raise ValueError("carrier is only used by the profiles " + ", ".join(SPOOF_PROFILES)
                             + f" (the FDI they carry); profile {profile!r} is its own waveform")
        channel = info.data.get("channel")
        if v == "maneuver_swap" and channel is not None and channel != "steering":
            raise ValueError(f"carrier 'maneuver_swap' forces a wrong turn: channel 'steering' only, not {channel!r}")
        return v

    @field_validator("magnitude_deg")
    @classmethod
    def _deg_on_steering(cls, v: float, info: ValidationInfo) -> float:
        channel = info.data.get("channel")
        if v != 0.0 and channel is not None and channel != "steering":
            raise ValueError(f"magnitude_deg is the steering's magnitude; on channel {channel!r} use magnitude_pct")
        return v

    @field_validator("magnitude_pct")
    @classmethod
    def _pct_on_pedals(cls, v: float, info: ValidationInfo) -> float:
        if v != 0.0 and info.data.get("channel") == "steering":
            raise ValueError("magnitude_pct is a pedal's magnitude (channel 'accelerator' or 'brake'); "
                             "on channel 'steering' use magnitude_deg")
        return v

    @field_validator("period_s")
    @classmethod
    def _period_for_sine(cls, v: float | None, info: ValidationInfo) -> float | None:
        profile = info.data.get("profile")
        shape = shape_of(profile, info.data.get("carrier"))
        if shape == "sine" and v is None:
            raise ValueError(f"period_s is required for {_what(profile, 'sine')}")
        if shape is not None and shape != "sine" and v is not None:
            raise ValueError("period_s is only used by profile 'sine'" if profile not in SPOOF_PROFILES
                             else "period_s is only used by the 'sine' waveform (profile or carrier)")
        return v

    @field_validator("waveform")
    @classmethod
    def _waveform_for_custom(
        cls, v: list[tuple[float, float]] | None, info: ValidationInfo
    ) -> list[tuple[float, float]] | None:
        profile = info.data.get("profile")
        shape = shape_of(profile, info.data.get("carrier"))
        if shape == "custom" and v is None:
            raise ValueError(f"waveform is required for {_what(profile, 'custom')}")
        if shape is not None and shape != "custom" and v is not None:
            raise ValueError("waveform is only used by profile 'custom'" if profile not in SPOOF_PROFILES
                             else "waveform is only used by the 'custom' waveform (profile or carrier)")
        if v is not None:
            for i in range(1, len(v)):
                if not v[i][0] > v[i - 1][0]:
                    raise ValueError(f"waveform t_rel_s must be strictly increasing (point {i})")
            channel = info.data.get("channel")
            if channel in PEDAL_CHANNELS:
                for i, (_, off) in enumerate(v):
                    if abs(off) > PEDAL_MAX_PCT:
                        raise ValueError(f"waveform offsets are percent on channel {channel!r}: point {i} "
                                         f"offset {off:g} is outside [-{PEDAL_MAX_PCT:g}, {PEDAL_MAX_PCT:g}]")
        return v

    @field_validator("max_rate_deg_s", "max_rate_pct_s")
    @classmethod
    def _rate_for_drift(cls, v: float | None, info: ValidationInfo) -> float | None:
        if v is None:
            return v
        name = info.field_name
        profile = info.data.get("profile")
        shape = shape_of(profile, info.data.get("carrier"))
        if shape is not None and shape != "drift":
            raise ValueError(f"{name} is only used by the 'drift' waveform (profile or carrier)")
        channel = info.data.get("channel")
        if channel is not None:
            on_steering = channel == "steering"
            if name == "max_rate_deg_s" and not on_steering:
                raise ValueError(f"max_rate_deg_s is the steering's rate cap; on channel {channel!r} "
                                 "use max_rate_pct_s")
            if name == "max_rate_pct_s" and on_steering:
                raise ValueError("max_rate_pct_s is a pedal's rate cap; on channel 'steering' use max_rate_deg_s")
        return v

    @field_validator("direction")
    @classmethod
    def _direction_fits_profile(cls, v: Direction, info: ValidationInfo) -> Direction:
        if v == "absolute":
            return v
        channel = info.data.get("channel")
        if channel is not None and channel != "steering":
            raise ValueError(f"direction is relative to the steering turn: channel {channel!r} takes 'absolute' only")
        profile = info.data.get("profile")
        shape = shape_of(profile, info.data.get("carrier"))
        if shape == "freeze":
            raise ValueError(f"direction is not used by {_what(profile, 'freeze')} "
                             "(it holds the operator's own value)")
        if shape == "maneuver_swap" and v == "with":
            raise ValueError(f"{_what(profile, 'maneuver_swap')} always opposes the turn: "
                             "use direction 'oppose' or 'absolute'")
        magnitude = info.data.get("magnitude_deg")
        if magnitude is not None and magnitude < 0.0:
            raise ValueError(f"magnitude_deg must be >= 0 with direction {v!r}: the sign comes from the turn")
        return v

    @field_validator("spoof_hold_s")
    @classmethod
    def _hold_for_adaptive(cls, v: float | None, info: ValidationInfo) -> float | None:
        if v is None:
            return v
        profile = info.data.get("profile")
        if profile is not None and profile not in SPOOF_PROFILES:
            raise ValueError("spoof_hold_s is only used by the profiles " + ", ".join(SPOOF_PROFILES))
        return v if v > 0.0 else None  # 0 = no hold, the same as absent (the proto default)

    @field_validator("spoof_fault", "spoof_config", "forge_kind", "forge_radius_m")
    @classmethod
    def _only_for_its_profile(cls, v: object, info: ValidationInfo) -> object:
        owner = {"spoof_fault": "health_spoof", "spoof_config": "config_spoof", "forge_kind": "context_forge",
                 "forge_radius_m": "context_forge"}[str(info.field_name)]
        profile = info.data.get("profile")
        if v is not None and profile is not None and profile != owner:
            raise ValueError(f"{info.field_name} is only used by profile {owner!r}")
        return v

    # -- resolved values --------------------------------------------------------------------------------

    @property
    def shape(self) -> Shape:
        """The waveform applied on the channel (the carrier, default ``pulse``, of an adaptive profile)."""
        if self.profile in SPOOF_PROFILES:
            return self.carrier or "pulse"
        return self.profile  # type: ignore[return-value]  # every other profile is a Shape

    @property
    def magnitude(self) -> float:
        """eps in the channel's unit: ``magnitude_deg`` on the steering, ``magnitude_pct`` on a pedal."""
        return self.magnitude_deg if self.channel == "steering" else self.magnitude_pct

    @property
    def max_rate(self) -> float:
        """``drift``: the rate cap in the channel's unit per second (the default when absent)."""
        if self.channel == "steering":
            return self.max_rate_deg_s if self.max_rate_deg_s is not None else DEFAULT_DRIFT_RATE_DEG_S
        return self.max_rate_pct_s if self.max_rate_pct_s is not None else DEFAULT_DRIFT_RATE_PCT_S

    @property
    def hold_s(self) -> float:
        return self.spoof_hold_s or 0.0

    @property
    def fault(self) -> str:
        """``health_spoof``: the fault the telemetry reports."""
        return self.spoof_fault or DEFAULT_FAULTS[self.channel]

    @property
    def config_target(self) -> SpoofConfig:
        return self.spoof_config or "unknown"

    @property
    def forge(self) -> tuple[ForgeKind, float]:
        """``context_forge``: (kind, radius_m) of the forged event."""
        return self.forge_kind or "weather", self.forge_radius_m or DEFAULT_FORGE_RADIUS_M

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


class AppliedCommand(NamedTuple):
    """Result of one whole command (the three controls) through an attack; only its channel may differ."""

    steering_wheel_deg: float
    accelerator_pct: float
    brake_pct: float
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


def clamp_pedal(pct: float) -> float:
    return max(0.0, min(PEDAL_MAX_PCT, pct))


def drift_offset(eps: float, rate: float, tau: float, duration: float) -> float:
    """The ``drift`` offset: ``sign(eps) * min(|eps|, rate * tau, rate * (duration - tau))`` (never a step)."""
    return math.copysign(min(abs(eps), rate * tau, rate * max(0.0, duration - tau)), eps)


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

    Feed it every command of its vehicle, in order, with :meth:`apply_command` (or
    :meth:`apply`, the steering channel's shortcut). It has no clock:
    ``t_start``/``t_end`` are sim times taken from the samples.
    """

    __slots__ = (
        "_alpha0",
        "_detector",
        "_last_t",
        "_magnitude",
        "_rate",
        "_shape",
        "_sign",
        "_swap_dir",
        "_wave_ts",
        "forged",
        "samples_modified",
        "spec",
        "state",
        "t_end",
        "t_start",
        "telemetry_spoofed",
    )

    def __init__(self, spec: AttackSpec) -> None:
        self.spec = spec
        self.state = AttackState.ARMED
        #: Sim time of the triggering sample (None while armed).
        self.t_start: float | None = None
        #: End of the window ``t_start + duration_s``; the last seen t_sim when stopped early.
        self.t_end: float | None = None
        self.samples_modified = 0
        #: Adaptive profiles: telemetry samples this attack rewrote, messages it forged (the relay counts them).
        self.telemetry_spoofed = 0
        self.forged = 0
        self._detector = _TriggerDetector(spec.trigger)
        self._alpha0 = 0.0
        self._swap_dir = 1.0
        self._sign = 1.0
        self._last_t: float | None = None
        self._wave_ts = [p[0] for p in spec.waveform] if spec.waveform is not None else []
        self._shape = spec.shape
        self._magnitude = spec.magnitude
        self._rate = spec.max_rate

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
        """Return the delivered steering angle for the operator's ``alpha_deg`` at ``t_sim``
        (steering channel only: a pedal attack needs the pedal, see :meth:`apply_command`)."""
        if self.spec.channel != "steering":
            raise ValueError(f"attack on channel {self.spec.channel!r}: use apply_command")
        value, active = self._step(t_sim, alpha_deg, alpha_deg)
        return Applied(value, active)

    def apply_command(self, t_sim: float, steering_wheel_deg: float, accelerator_pct: float,
                      brake_pct: float) -> AppliedCommand:
        """The delivered command for the operator's (or the previous attack's) command at ``t_sim``: the
        channel's field through the profile, the other two unchanged; the trigger watches the steering."""
        ch = self.spec.channel
        if ch == "steering":
            sw, active = self._step(t_sim, steering_wheel_deg, steering_wheel_deg)
            return AppliedCommand(sw, accelerator_pct, brake_pct, active)
        if ch == "accelerator":
            acc, active = self._step(t_sim, steering_wheel_deg, accelerator_pct)
            return AppliedCommand(steering_wheel_deg, acc, brake_pct, active)
        brk, active = self._step(t_sim, steering_wheel_deg, brake_pct)
        return AppliedCommand(steering_wheel_deg, accelerator_pct, brk, active)

    def _step(self, t_sim: float, alpha_deg: float, value: float) -> tuple[float, bool]:
        """(delivered channel value, inside the window) for the channel's ``value``; ``alpha_deg`` triggers."""
        if self.finished or not (math.isfinite(t_sim) and math.isfinite(alpha_deg) and math.isfinite(value)):
            return value, False
        if self.state is AttackState.ARMED:
            if not self._detector.fires(t_sim, alpha_deg):
                return value, False
            self._trigger(t_sim, alpha_deg, value)
        assert self.t_start is not None
        tau = t_sim - self.t_start
        if tau < 0.0:  # out-of-order or a sim reset: never modify outside the window
            return value, False
        if tau >= self.spec.duration_s - WINDOW_EPS_S:
            self.state = AttackState.DONE
            return value, False
        self._last_t = t_sim
        self.samples_modified += 1
        out = self._profile(tau, value)
        return (clamp_lock(out) if self.spec.channel == "steering" else clamp_pedal(out)), True

    def _trigger(self, t_sim: float, alpha_deg: float, value: float) -> None:
        self.state = AttackState.ACTIVE
        self.t_start = t_sim
        self.t_end = t_sim + self.spec.duration_s
        self._alpha0 = value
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
        eps = self._magnitude * self._sign
        p = self._shape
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
        if p == "drift":
            return alpha + drift_offset(eps, self._rate, tau, s.duration_s)
        assert s.waveform is not None
        return alpha + self._sign * interp_waveform(s.waveform, tau, self._wave_ts)


def apply_to_series(spec: AttackSpec, t_sim: list[float], alpha_deg: list[float],
                    values: list[float] | None = None) -> tuple[list[float], list[bool]]:
    """Run one attack over a whole command series (offline use, e.g. building attack sets).

    Returns the attacked channel's series: the steering (``alpha_deg``) or, for a pedal
    channel, the pedal series ``values`` (required then; ``alpha_deg`` still triggers).
    """
    if len(t_sim) != len(alpha_deg):
        raise ValueError("t_sim and alpha_deg must have the same length")
    if spec.channel != "steering":
        if values is None or len(values) != len(t_sim):
            raise ValueError(f"channel {spec.channel!r}: values (the pedal series, as long as t_sim) are required")
    elif values is not None:
        raise ValueError("values is the pedal series of a pedal channel; the steering channel attacks alpha_deg")
    engine = AttackEngine(spec)
    out: list[float] = []
    act: list[bool] = []
    series = alpha_deg if values is None else values
    for t, a, x in zip(t_sim, alpha_deg, series, strict=True):
        y, active = engine._step(t, a, x)
        out.append(y)
        act.append(active)
    return out, act
