"""Stealth telemetry rewriting (pure): hide an attack from everything but physics.

During a stealth attack the MITM also sits on the vehicle -> operator path
(``telemetry/raw`` -> ``telemetry``) and rewrites the two signals that would
otherwise give the injection away directly:

- the **command echo** (``echo.steering_wheel_deg`` of the executed command,
  identified by ``echo.seq``) is set back to the operator's original value for
  that seq (a bounded map of recent seq -> original alpha per vehicle);
- the **measured steering-wheel feedback** (actuator side, after the steering
  lag) is corrected by subtracting the injected offset passed through a
  first-order lag ``tau * dy/dt = u - y`` with ``tau = 0.12 s`` (the attacker's
  estimate of the actuator; exact zero-order-hold discretisation on the
  telemetry time stamps). The input ``u`` is the offset of the command the
  vehicle reports executing (echo.seq), 0 for commands that were not modified.

A stealth attack on a **pedal** channel (``accelerator`` or ``brake``) hides
that pedal the same way, without a lag: the vehicle reports its executed pedal
position exactly (a digital echo, no actuator model), so ``echo.<pedal>_pct``
is set back to the operator's original value and the pedal feedback
``<pedal>_pct`` has the injected offset subtracted (clamped to [0, 100] %), on
the telemetry samples whose ``echo.seq`` names a command it modified. A channel
is hidden when a stealth attack on *that* channel modified the command; the
other channels' echo and feedback are left as they are (a non-stealth steering
attack running beside a stealth brake attack stays visible in the steering echo).

Physics signals (yaw rate, accelerations, wheel/motor speeds, GPS, ...) are
never touched: that is what the physics-informed detector has to work with.

After the attack window the lag state decays towards 0; rewriting continues
until it is below :data:`SETTLED_DEG`, then the rewriter goes idle and the
relay forwards the raw bytes again.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass

#: The attacker's estimate of the steering actuator time constant.
ACTUATOR_TAU_S = 0.12
#: Below this |lag state| the correction is considered finished.
SETTLED_DEG = 1e-3
#: Telemetry period assumed for the first sample (10 Hz).
NOMINAL_DT_S = 0.1
#: Recent modified commands remembered per vehicle (25 s at 10 Hz).
MAX_SEQ_MEMORY = 256


@dataclass(frozen=True, slots=True)
class Injected:
    """What the MITM did to one command (the channels it hides)."""

    original_deg: float
    delivered_deg: float
    #: (original, delivered) pedal positions of a hidden pedal; None when that pedal is not hidden.
    accel_pct: tuple[float, float] | None = None
    brake_pct: tuple[float, float] | None = None
    #: Whether the steering is hidden (False: only a pedal is; the steering echo and feedback stay as they are).
    steering: bool = True

    @property
    def offset_deg(self) -> float:
        return self.delivered_deg - self.original_deg if self.steering else 0.0


@dataclass(frozen=True, slots=True)
class Rewrite:
    """Result of :meth:`StealthRewriter.rewrite`; ``changed`` False means forward the raw bytes.

    The pedal fields are None when that pedal is left as it is."""

    echo_sw_deg: float
    feedback_sw_deg: float
    changed: bool
    echo_accel_pct: float | None = None
    feedback_accel_pct: float | None = None
    echo_brake_pct: float | None = None
    feedback_brake_pct: float | None = None


def _unpedal(pair: tuple[float, float] | None, feedback_pct: float) -> tuple[float | None, float | None]:
    """(echo, feedback) of a hidden pedal: the original, and the feedback minus the injected offset."""
    if pair is None:
        return None, None
    original, delivered = pair
    return original, max(0.0, min(100.0, feedback_pct - (delivered - original)))


class FirstOrderLag:
    """``tau * dy/dt = u - y``, exact for a piecewise-constant input."""

    __slots__ = ("tau_s", "y")

    def __init__(self, tau_s: float = ACTUATOR_TAU_S) -> None:
        if not (math.isfinite(tau_s) and tau_s > 0.0):
            raise ValueError("tau_s must be positive and finite")
        self.tau_s = tau_s
        self.y = 0.0

    def step(self, u: float, dt: float) -> float:
        if dt > 0.0:
            self.y += (1.0 - math.exp(-dt / self.tau_s)) * (u - self.y)
        return self.y


class StealthRewriter:
    """Per-vehicle state of the stealth rewriting (no clock: times are ``t_sim``)."""

    __slots__ = ("_injected", "_lag", "_max", "_t_prev")

    def __init__(self, tau_s: float = ACTUATOR_TAU_S, max_seq_memory: int = MAX_SEQ_MEMORY) -> None:
        if max_seq_memory < 1:
            raise ValueError("max_seq_memory must be >= 1")
        self._injected: OrderedDict[int, Injected] = OrderedDict()
        self._lag = FirstOrderLag(tau_s)
        self._max = max_seq_memory
        self._t_prev: float | None = None

    def record(self, seq: int, original_deg: float, delivered_deg: float, *, steering: bool = True,
               accel_pct: tuple[float, float] | None = None, brake_pct: tuple[float, float] | None = None) -> None:
        """Remember a command modified under a stealth attack (bounded, oldest evicted).

        ``steering``: whether the steering is hidden; ``accel_pct`` / ``brake_pct``: (original,
        delivered) of a hidden pedal."""
        self._injected[seq] = Injected(original_deg, delivered_deg, accel_pct, brake_pct, steering)
        self._injected.move_to_end(seq)
        while len(self._injected) > self._max:
            self._injected.popitem(last=False)

    def lookup(self, seq: int) -> Injected | None:
        return self._injected.get(seq)

    @property
    def lag_deg(self) -> float:
        """The current estimate of the offset seen at the actuator."""
        return self._lag.y

    @property
    def idle(self) -> bool:
        """Nothing remembered and nothing left to correct: safe to drop this rewriter."""
        return not self._injected and abs(self._lag.y) < SETTLED_DEG

    def rewrite(self, t_sim: float, echo_seq: int, echo_sw_deg: float, feedback_sw_deg: float, *,
                feedback_accel_pct: float = 0.0, feedback_brake_pct: float = 0.0) -> Rewrite:
        """Rewrite one telemetry sample of this vehicle (call for every sample, in order); the pedal
        feedback is needed only to hide a pedal."""
        dt = NOMINAL_DT_S if self._t_prev is None else t_sim - self._t_prev
        if math.isfinite(t_sim) and (self._t_prev is None or t_sim > self._t_prev):
            self._t_prev = t_sim
        self.forget_before(echo_seq)
        inj = self._injected.get(echo_seq)
        u = inj.offset_deg if inj is not None else 0.0
        y = self._lag.step(u, dt) if math.isfinite(dt) else self._lag.y
        if inj is None and abs(y) < SETTLED_DEG:
            self._lag.y = 0.0
            return Rewrite(echo_sw_deg, feedback_sw_deg, False)
        if inj is None:
            return Rewrite(echo_sw_deg, feedback_sw_deg - y, True)
        echo = inj.original_deg if inj.steering else echo_sw_deg
        if inj.accel_pct is None and inj.brake_pct is None:
            return Rewrite(echo, feedback_sw_deg - y, True)
        ea, fa = _unpedal(inj.accel_pct, feedback_accel_pct)
        eb, fb = _unpedal(inj.brake_pct, feedback_brake_pct)
        return Rewrite(echo, feedback_sw_deg - y, True, ea, fa, eb, fb)

    def forget_before(self, seq: int) -> None:
        """Drop remembered commands older than ``seq`` (the vehicle has moved past them)."""
        while self._injected:
            first = next(iter(self._injected))
            if first >= seq:
                break
            self._injected.popitem(last=False)
