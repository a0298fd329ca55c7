"""Telemetry feature vectors for the physics-informed turn classifier (pure numpy, no torch).

A *feature set* is an ordered list of column names; one telemetry event
(:class:`tod_detector.events.Telemetry`) gives one row (``float32``), a window of
consecutive rows is what the LSTM classifies.
The sets follow the paper (PCADS-PI, data generation):

- ``A``: the ToD inputs as the vehicle executed them, i.e. the telemetry's
  steering-wheel, accelerator and brake *feedback*. Under a stealth attack the
  MITM rewrites the steering feedback, so ``A`` then sees the operator's value.
- ``B``, ``C``, ``D``: the physical parameters of ``ev1``, ``ev2`` and ``ev4``:
  battery (terminal voltage, current), vehicle dynamics (longitudinal velocity,
  ax/ay/az, yaw rate, roll, pitch) and, per motor in the telemetry's motor
  order, speed, torque and power (1, 2 or 4 motors). Never the steering or
  pedal feedback, the heading (absolute orientation says nothing about the
  turn), the SOC (too slow) or the wheel speeds (not in the paper's list; they
  are kept in :data:`RAW_FIELDS` for other uses).

:data:`RAW_FIELDS` is the superset stored by the lab's datasets; every feature
set is a column selection of it (:func:`raw_indices`). Motor slots a message
does not have are 0 in the raw row (as the physics core masks them), but a
feature set that needs more motors than the message carries is an error.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from operator import attrgetter
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from tod_detector.events import Telemetry

FloatRows = npt.NDArray[np.float32]

MAX_MOTORS: Final = 4
N_WHEELS: Final = 4

_MOTOR_QUANTITIES: Final = ("speed_rpm", "torque_nm", "power_w")


def motor_fields(n: int) -> list[str]:
    """``m<k>_speed_rpm, m<k>_torque_nm, m<k>_power_w`` for motors ``0..n-1`` (telemetry order)."""
    return [f"m{k}_{q}" for k in range(n) for q in _MOTOR_QUANTITIES]


#: The executed ToD inputs (telemetry feedback, actuator side).
TOD_INPUTS: Final = ("steering_wheel_deg", "accelerator_pct", "brake_pct")
#: Battery and vehicle dynamics, common to every drivetrain.
PHYSICS_COMMON: Final = (
    "battery_voltage_v",
    "battery_current_a",
    "velocity_mps",
    "ax_mps2",
    "ay_mps2",
    "az_mps2",
    "yaw_rate_radps",
    "roll_rad",
    "pitch_rad",
)

#: Every per-tick column the lab stores (the feature sets select from these).
RAW_FIELDS: Final[tuple[str, ...]] = (
    *TOD_INPUTS,
    "battery_soc",
    *PHYSICS_COMMON,
    "heading_rad",
    *motor_fields(MAX_MOTORS),
    *(f"wheel{k}_radps" for k in range(N_WHEELS)),
    "echo_steering_wheel_deg",
    "echo_accelerator_pct",
    "echo_brake_pct",
)

FEATURE_SETS: Final[dict[str, tuple[str, ...]]] = {
    "A": TOD_INPUTS,
    "B": (*PHYSICS_COMMON, *motor_fields(1)),
    "C": (*PHYSICS_COMMON, *motor_fields(2)),
    "D": (*PHYSICS_COMMON, *motor_fields(4)),
}

#: The physics feature set of each drivetrain configuration (the paper's B, C, D).
CONFIG_FEATURE_SET: Final[dict[str, str]] = {"ev1": "B", "ev2": "C", "ev4": "D"}

_RAW_INDEX: Final = {name: i for i, name in enumerate(RAW_FIELDS)}
_SCALARS: Final = (*TOD_INPUTS, "battery_soc", *PHYSICS_COMMON, "heading_rad")


def feature_names(feature_set: str) -> list[str]:
    """The ordered column names of ``feature_set`` (``"A"``..``"D"``, or ``"RAW"``)."""
    if feature_set == "RAW":
        return list(RAW_FIELDS)
    try:
        return list(FEATURE_SETS[feature_set])
    except KeyError:
        raise ValueError(f"unknown feature set {feature_set!r}; expected one of A, B, C, D, RAW") from None


def motors_needed(feature_set: str) -> int:
    """How many motors a message must carry for ``feature_set``."""
    names = feature_names(feature_set)
    return 0 if feature_set == "RAW" else sum(1 for n in names if n.endswith("_speed_rpm"))


def raw_indices(feature_set: str) -> npt.NDArray[np.intp]:
    """Column indices of ``feature_set`` in a :data:`RAW_FIELDS` row."""
    return np.array([_RAW_INDEX[n] for n in feature_names(feature_set)], dtype=np.intp)


def raw_row(msg: Telemetry) -> FloatRows:
    """One :data:`RAW_FIELDS` row (``float32``); absent motors, wheels and echo are 0.

    A value beyond float32's range becomes +-inf (no warning; :func:`telemetry_features` rejects it)."""
    with np.errstate(over="ignore"):
        return _raw_row(msg)


def _raw_row(msg: Telemetry) -> FloatRows:
    out = np.zeros(len(RAW_FIELDS), dtype=np.float32)
    for i, name in enumerate(_SCALARS):
        out[i] = getattr(msg, name)
    base = len(_SCALARS)
    for k, m in enumerate(msg.motors[:MAX_MOTORS]):
        j = base + 3 * k
        out[j] = m.speed_rpm
        out[j + 1] = m.torque_nm
        out[j + 2] = m.power_w
    base += 3 * MAX_MOTORS
    for k, w in enumerate(msg.wheel_speed_radps[:N_WHEELS]):
        out[base + k] = w
    base += N_WHEELS
    if (e := msg.echo) is not None:
        out[base] = e.steering_wheel_deg
        out[base + 1] = e.accelerator_pct
        out[base + 2] = e.brake_pct
    return out


#: Doubles below this magnitude round to a finite float32 (the midpoint between FLT_MAX and 2**128 rounds up).
_F32_LIMIT: Final = (2.0 - 2.0**-24) * 2.0**127


def _direct_plan(feature_set: str) -> tuple[Callable[[Any], tuple[float, ...]], int] | None:
    """How a set's row is read straight from a message: its scalar fields (one ``attrgetter``) then the first ``n``
    motors' speed, torque and power, when the set is laid out so (A, B, C, D); None otherwise."""
    names = FEATURE_SETS.get(feature_set)
    if names is None:
        return None
    scalars = [n for n in names if n in _SCALARS]
    n = motors_needed(feature_set)
    if len(scalars) < 2 or tuple(names) != (*scalars, *motor_fields(n)):
        return None
    return attrgetter(*scalars), n


_DIRECT: Final = {fs: plan for fs in FEATURE_SETS if (plan := _direct_plan(fs)) is not None}


def telemetry_features(msg: Telemetry, feature_set: str) -> FloatRows:
    """One feature row (``float32``, shape ``(F,)``) of ``feature_set`` from one Telemetry message.

    Raises ``ValueError`` for an unknown set, a message with fewer motors than the
    set needs, or a non-finite value.
    """
    plan = _DIRECT.get(feature_set)
    if plan is not None:
        # the row of raw_row's columns without building the raw row (the same float32 values)
        get, need = plan
        motors = msg.motors
        if len(motors) < need:
            raise ValueError(f"feature set {feature_set} needs {need} motors, the telemetry has {len(motors)}")
        vals = list(get(msg))
        for k in range(need):
            m = motors[k]
            vals += (m.speed_rpm, m.torque_nm, m.power_w)
        if math.isfinite(sum(vals)) and max(vals) < _F32_LIMIT and min(vals) > -_F32_LIMIT:
            return np.array(vals, dtype=np.float32)  # every value finite, and finite in float32
        with np.errstate(over="ignore"):
            row = np.array(vals, dtype=np.float32)
        if not np.all(np.isfinite(row)):
            raise ValueError("telemetry has a non-finite feature value")
        return row
    need = motors_needed(feature_set)
    if len(msg.motors) < need:
        raise ValueError(f"feature set {feature_set} needs {need} motors, the telemetry has {len(msg.motors)}")
    row = raw_row(msg)
    if feature_set != "RAW":
        row = row[raw_indices(feature_set)]
    if not np.all(np.isfinite(row)):
        raise ValueError("telemetry has a non-finite feature value")
    return row


def telemetry_features_batch(msgs: Sequence[Telemetry], feature_set: str) -> FloatRows:
    """Rows of ``feature_set`` for consecutive messages: shape ``(len(msgs), F)``, ``float32``."""
    width = len(feature_names(feature_set))
    out = np.empty((len(msgs), width), dtype=np.float32)
    for i, m in enumerate(msgs):
        out[i] = telemetry_features(m, feature_set)
    return out


def select(raw: npt.NDArray[np.floating], feature_set: str) -> FloatRows:
    """The ``feature_set`` columns of raw rows (``(..., len(RAW_FIELDS))`` -> ``(..., F)``)."""
    if raw.shape[-1] != len(RAW_FIELDS):
        raise ValueError(f"raw rows must have {len(RAW_FIELDS)} columns, got {raw.shape[-1]}")
    return np.asarray(raw[..., raw_indices(feature_set)], dtype=np.float32)
