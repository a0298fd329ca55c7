"""PCADS-PI, the paper's rule: does the physical signature of the turn match the expected one?

Per vehicle, a ring buffer keeps the feature rows of its drivetrain's feature set
(ev1 -> B, ev2 -> C, ev4 -> D). When the vehicle comes within ``GATE_M`` of the
next route intersection whose expected maneuver is a turn (lt, rt, ut), the
stage watches the operator's *sent* steering for the turn start (injection point
1); the window is anchored there exactly as the training windows are
(``ANCHOR_LEAD_S`` before it, ``window`` samples long). Once the window is
complete it waits in a queue, and :meth:`TurnSignatureStage.flush` classifies
every waiting window of every vehicle in one onnxruntime call per model. The
anomaly rule is the paper's: ``log P(expected) < log P(other)`` for some other
turn class, with one physical guard: a U-turn turns the van by 180 deg, so a window whose
measured yaw rate integrates to less than ``UTURN_MIN_HEADING_DEG`` cannot show one, and ``ut``
is then not an "other" class the expected one is compared with (on the adverse day a hesitant
driver crawling into a junction on ice turns by 5-25 deg in the whole window; the classifiers,
which never saw such a window, call that a U-turn with near certainty: 6 of the 15 clean-run alarms
there). The guard needs the yaw rate among the set's features (B, C, D; not A).

The residual under a drivetrain the detector cannot trust (:class:`PinnedResidual`): the core
pins each vehicle's config and passes it; for a vehicle that never reported a known one it
passes :data:`CONSERVATIVE`, a default model (:func:`conservative_config`: the shipped model
that fits its own clean logs worst) whose sensor noise is held at ``NOISE_MAX`` and whose
gain uncertainty is held at ``GAIN_PRIOR_SD`` (:class:`ConservativeResidualModel`): the
residual keeps running instead of switching off. The turn stage has no such model: it stays
off for an unknown drivetrain (the core says so in the alert's evidence).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import numpy.typing as npt

from tod_common.clock import SIM_DT
from tod_common.maneuver import Maneuver, TurnStart
from tod_detector.events import Telemetry
from tod_detector.features import CONFIG_FEATURE_SET, feature_names, telemetry_features
from tod_detector.reference import RefIntersection
from tod_detector.residual import (
    CHANNELS,
    GAIN_PRIOR_SD,
    NOISE_MAX,
    ResidualCalibration,
    ResidualDetector,
    ResidualModel,
)

TURNS = (Maneuver.LEFT, Maneuver.RIGHT, Maneuver.UTURN)
#: The turn-start search begins this close to the turn (as the training samples' gate).
GATE_M = 40.0
#: The window starts this long before the turn start (as the training windows).
ANCHOR_LEAD_S = 2.0
#: A window whose measured heading changes by less than this cannot be a U-turn (see the module docstring).
UTURN_MIN_HEADING_DEG = 90.0


class Classifier(Protocol):
    """The seam to the ONNX model (:class:`tod_detector.turn_model.TurnClassifier` implements it)."""

    @property
    def classes(self) -> list[str]: ...

    @property
    def window(self) -> int: ...

    def log_proba(self, windows: npt.ArrayLike) -> npt.NDArray[np.float32]: ...


class RowRing:
    """The last ``capacity`` feature rows of one vehicle with their sim times (bounded)."""

    def __init__(self, capacity: int, width: int) -> None:
        self.rows = np.zeros((capacity, width), dtype=np.float32)
        self.t = np.full(capacity, -np.inf)
        self.n = 0  # rows written so far

    def append(self, t_sim: float, row: npt.NDArray[np.float32]) -> None:
        i = self.n % len(self.t)
        self.rows[i] = row
        self.t[i] = t_sim
        self.n += 1

    @property
    def last_t(self) -> float:
        return float(self.t[(self.n - 1) % len(self.t)]) if self.n else -np.inf

    def window_ending_at(self, t_end: float, length: int) -> npt.NDArray[np.float32] | None:
        """``length`` consecutive rows, the last at or before ``t_end``; None if not (or no longer) held."""
        cap = len(self.t)
        if self.n < length:
            return None
        newest = self.n - 1
        # walk back from the newest row to the last one not after t_end
        k = newest
        while k >= 0 and newest - k < cap and self.t[k % cap] > t_end + 1e-9:
            k -= 1
        if k < 0 or newest - k >= cap or k - length + 1 < max(0, self.n - cap):
            return None
        idx = np.arange(k - length + 1, k + 1) % cap
        return self.rows[idx]


@dataclass(frozen=True, slots=True)
class TurnVerdict:
    vehicle_id: str
    intersection: RefIntersection
    t_center: float
    t_decided: float
    log_proba: dict[str, float]
    anomalous: bool  # the paper's rule

    @property
    def predicted(self) -> str:
        return max(self.log_proba, key=lambda c: self.log_proba[c])


@dataclass
class _Pending:
    intersection: RefIntersection
    t_center: float  # the anchor: the turn start
    t_due: float


@dataclass
class _Gate:
    intersection: RefIntersection
    t_gate: float
    turn_start: TurnStart = field(default_factory=TurnStart)


@dataclass
class _Vehicle:
    feature_set: str
    ring: RowRing
    pending: list[_Pending] = field(default_factory=list)
    gate: _Gate | None = None
    gated: set[str] = field(default_factory=set)  # intersections already gated (once each)


class TurnSignatureStage:
    MAX_PENDING = 8

    def __init__(self, classifiers: Mapping[str, Classifier],
                 feature_set_of: Mapping[str, str] = CONFIG_FEATURE_SET) -> None:
        """``classifiers`` by feature set; ``feature_set_of`` maps a drivetrain to the set its
        vehicles are judged on (the physics sets by default; the evaluation also runs ``A``)."""
        self.classifiers = dict(classifiers)
        self.feature_set_of = dict(feature_set_of)
        self.vehicles: dict[str, _Vehicle] = {}
        #: windows waiting for :meth:`flush`: (vehicle, the feature set its rows were taken in, pending, window)
        self._ready: list[tuple[str, str, _Pending, npt.NDArray[np.float32]]] = []
        #: Every verdict of the last :meth:`flush` (anomalous or not): live state and evaluation read it.
        self.last_verdicts: list[TurnVerdict] = []

    def _vehicle(self, vid: str, config: str) -> _Vehicle | None:
        v = self.vehicles.get(vid)
        fs = self.feature_set_of.get(config)
        if fs is None or fs not in self.classifiers:
            return None
        if v is None or v.feature_set != fs:
            clf = self.classifiers[fs]
            width = len(feature_names(fs))
            v = self.vehicles[vid] = _Vehicle(fs, RowRing(2 * clf.window + 20, width))
        return v

    def on_telemetry(self, vid: str, config: str, msg: Telemetry) -> None:
        v = self._vehicle(vid, config)
        if v is None:
            return
        try:
            row = telemetry_features(msg, v.feature_set)
        except ValueError:
            return  # e.g. fewer motors than the set needs: no physics verdict for this vehicle
        v.ring.append(msg.header.t_sim, row)
        t = msg.header.t_sim
        clf = self.classifiers[v.feature_set]
        still: list[_Pending] = []
        for p in v.pending:
            if t + 1e-9 < p.t_due:
                still.append(p)
                continue
            w = v.ring.window_ending_at(p.t_due, clf.window)
            if w is not None:
                self._ready.append((vid, v.feature_set, p, w.copy()))
        v.pending = still

    def approach(self, vid: str, intersection: RefIntersection, t_sim: float) -> None:
        """The vehicle is within ``GATE_M`` of ``intersection``: look for the turn start from now on."""
        v = self.vehicles.get(vid)
        if v is None or intersection.maneuver not in TURNS or intersection.id in v.gated:
            return
        if len(v.gated) > 4096:
            v.gated.clear()
        v.gated.add(intersection.id)
        v.gate = _Gate(intersection, t_sim)

    def on_command(self, vid: str, t_sim: float, sw_deg: float) -> None:
        """An operator command as sent: anchors the pending window at the turn start."""
        v = self.vehicles.get(vid)
        if v is None or v.gate is None or t_sim < v.gate.t_gate or not v.gate.turn_start.update(sw_deg):
            return
        self._anchor(v, v.gate.intersection, t_sim)

    def passed(self, vid: str, intersection_id: str, t_center: float) -> None:
        """The vehicle left the intersection's zone. If the operator never started the expected turn
        there (a detour, or an attack that took over the steering), judge the window around the
        passage instead, anchored ``ANCHOR_LEAD_S`` before its closest approach."""
        v = self.vehicles.get(vid)
        if v is None or v.gate is None or v.gate.intersection.id != intersection_id:
            return
        self._anchor(v, v.gate.intersection, max(v.gate.t_gate, t_center - ANCHOR_LEAD_S))

    def _anchor(self, v: _Vehicle, intersection: RefIntersection, t_anchor: float) -> None:
        clf = self.classifiers[v.feature_set]
        lead = round(ANCHOR_LEAD_S / SIM_DT)
        t_due = t_anchor + (clf.window - lead - 1) * SIM_DT
        if len(v.pending) < self.MAX_PENDING:
            v.pending.append(_Pending(intersection, t_anchor, t_due))
        v.gate = None

    def forget(self, vid: str) -> None:
        self.vehicles.pop(vid, None)
        self._ready = [r for r in self._ready if r[0] != vid]

    def flush(self, on_error: Callable[[str, BaseException], None] | None = None) -> list[TurnVerdict]:
        """Classify every waiting window: one batched model call per feature set.

        With ``on_error``, a feature set whose model call fails is reported as
        ``on_error("check.turn_signature", exc)`` and the other sets' verdicts are still
        returned (its windows are dropped: they are not retried); without, it raises."""
        ready, self._ready = self._ready, []
        out: list[TurnVerdict] = []
        by_set: dict[str, list[tuple[str, _Pending, npt.NDArray[np.float32]]]] = {}
        for vid, fs, p, w in ready:
            # grouped by the set the window was built in: a vehicle whose drivetrain changed since (a new
            # config in its telemetry) still has its earlier window judged by the model of that window
            if vid in self.vehicles:
                by_set.setdefault(fs, []).append((vid, p, w))
        for fs, items in by_set.items():
            try:
                out.extend(self._classify(fs, items))
            except Exception as exc:
                if on_error is None:
                    raise
                on_error("check.turn_signature", exc)
        self.last_verdicts = out
        return out

    def _classify(self, fs: str, items: list[tuple[str, _Pending, npt.NDArray[np.float32]]]) -> list[TurnVerdict]:
        clf = self.classifiers[fs]
        lp = clf.log_proba(np.stack([w for _, _, w in items]))
        names = feature_names(fs)
        yaw = names.index("yaw_rate_radps") if "yaw_rate_radps" in names else None
        out = []
        for (vid, p, w), row in zip(items, lp, strict=True):
            probs = {c: float(x) for c, x in zip(clf.classes, row, strict=True)}
            exp = str(p.intersection.maneuver)
            others = [c for c in clf.classes if c != exp]
            if yaw is not None and not could_be_uturn(w[:, yaw]):
                others = [c for c in others if c != str(Maneuver.UTURN)]
            anomalous = any(probs[exp] < probs[c] for c in others)
            out.append(TurnVerdict(vid, p.intersection, p.t_center, p.t_due, probs, anomalous))
        return out


def could_be_uturn(yaw_rate_radps: npt.NDArray[np.float32]) -> bool:
    """Whether a window's measured yaw rate turns the van by at least ``UTURN_MIN_HEADING_DEG``."""
    heading = float(np.sum(yaw_rate_radps, dtype=np.float64)) * SIM_DT
    return abs(math.degrees(heading)) >= UTURN_MIN_HEADING_DEG


def shipped_stage(on_missing: Callable[[str], None] | None = None) -> TurnSignatureStage | None:
    """The stage over the shipped turn classifiers (B, C, D: one per drivetrain), as the service runs it;
    ``on_missing(feature_set)`` hears of a set that ships no model; None when none ships."""
    from tod_detector.turn_model import shipped

    classifiers = {}
    for fs in ("B", "C", "D"):
        try:
            classifiers[fs] = shipped(fs)
        except FileNotFoundError:
            if on_missing is not None:
                on_missing(fs)
    return TurnSignatureStage(classifiers) if classifiers else None


# -- the residual under an untrusted drivetrain ----------------------------------------------------------

#: The residual's key for the conservative default model (never a drivetrain name).
CONSERVATIVE = "conservative"


def conservative_config(cal: ResidualCalibration) -> str | None:
    """The shipped drivetrain model the default runs: the one whose identification fit its clean logs
    worst (sum over channels of the fit's residual RMS over the calibrated noise floor), else the first;
    None when the calibration has no model."""
    if not cal.models:
        return None
    configs = cal.identification.get("configs", {}) if isinstance(cal.identification, dict) else {}

    def misfit(name: str) -> float:
        rms = configs.get(name, {}).get("residual_rms", {}) if isinstance(configs.get(name), dict) else {}
        total = 0.0
        for ch in CHANNELS:
            v, floor = rms.get(ch), cal.sigmas[ch].floor
            if isinstance(v, int | float) and math.isfinite(v) and floor > 0.0:
                total += float(v) / floor
        return total

    return max(sorted(cal.models), key=misfit)


class ConservativeResidualModel(ResidualModel):
    """A residual model at the worst plausible levels: sensor noise held at NOISE_MAX x the floor (never
    learned down), the response gain's uncertainty held at the fleet's spread GAIN_PRIOR_SD (the gain itself
    is still learned, bounded, as for every van)."""

    def _learn_noise(self, i: int, e: float, floor: float, sigma: float, dt: float) -> None:
        self.noise[i] = NOISE_MAX

    @property
    def gain_sd(self) -> float:
        return GAIN_PRIOR_SD


class PinnedResidual(ResidualDetector):
    """The residual detector as the core runs it: fed the pinned config, or :data:`CONSERVATIVE`."""

    def __init__(self, calibration: ResidualCalibration) -> None:
        self.default_config = conservative_config(calibration)
        models = dict(calibration.models)
        if self.default_config is not None:
            models[CONSERVATIVE] = calibration.models[self.default_config]
        super().__init__(calibration, models)

    def describe(self, config: str) -> str:
        """Which model runs for ``config`` (for alert evidence)."""
        if config != CONSERVATIVE:
            return f"pinned {config}" if config in self.models else f"off (no model for {config})"
        if self.default_config is None:
            return "off (no model shipped)"
        return (f"conservative default ({self.default_config} parameters, noise x{NOISE_MAX:g} held, "
                f"gain sd {GAIN_PRIOR_SD:g} held)")

    def _model_for(self, config: str) -> ResidualModel | None:
        # the base class builds a learning model on a config change: for the default, the held one
        if config == CONSERVATIVE and CONSERVATIVE in self.models:
            return ConservativeResidualModel(self.models[CONSERVATIVE], self.cal)
        return super()._model_for(config)
