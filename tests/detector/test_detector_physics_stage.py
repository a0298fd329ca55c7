"""The turn-signature stage: ring buffers, window scheduling, batching and the paper's rule.

The ONNX model sits behind the ``Classifier`` seam; here a fake that records its
calls stands in for it (the real models are exercised in tests/lab and tests/e2e).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import pytest

from tod_common.maneuver import Maneuver
from tod_detector import events
from tod_detector.features import feature_names, telemetry_features
from tod_detector.physics_stage import RowRing, TurnSignatureStage
from tod_detector.reference import RefIntersection
from tod_proto import codec, tod_pb2


class RecordingClassifier:
    """Says 'lt' with log-prob -0.1 when the mean yaw rate is positive, 'rt' otherwise."""

    def __init__(self) -> None:
        self.classes = ["lt", "rt", "ut"]
        self.window = 40
        self.calls: list[tuple[int, ...]] = []

    def log_proba(self, windows: npt.ArrayLike) -> npt.NDArray[np.float32]:
        w = np.asarray(windows)
        self.calls.append(w.shape)
        yaw = w[:, :, feature_names("D").index("yaw_rate_radps")].mean(axis=1)
        lt = np.where(yaw > 0, -0.1, -3.0)
        rt = np.where(yaw > 0, -3.0, -0.1)
        return np.stack([lt, rt, np.full_like(lt, -5.0)], axis=1).astype(np.float32)


def _tlm(vid: str, seq: int, yaw: float) -> tod_pb2.Telemetry:
    t = tod_pb2.Telemetry(header=codec.header(vid, seq, round(0.1 * (seq + 1), 3)), yaw_rate_radps=yaw,
                          config=tod_pb2.DRIVETRAIN_CONFIG_EV4)
    for _ in range(4):
        t.motors.add()
    return t


def _it(man: Maneuver) -> RefIntersection:
    return RefIntersection("I01", 0.0, 0.0, 48.0, 11.0, man, 10.0, 5.0, 1, 0.0)


def test_ring_windows() -> None:
    r = RowRing(capacity=10, width=1)
    for k in range(25):
        r.append(k * 0.1, np.array([k], dtype=np.float32))
    w = r.window_ending_at(2.0, 5)
    assert w is not None and w[:, 0].tolist() == [16, 17, 18, 19, 20]
    assert r.window_ending_at(0.9, 5) is None  # overwritten already
    assert r.window_ending_at(2.4, 11) is None  # longer than the ring


def _drive(st: TurnSignatureStage, vid: str, seqs: range, yaw: float, sw: float = 0.0) -> None:
    for seq in seqs:
        msg = _tlm(vid, seq, yaw)
        st.on_telemetry(vid, "ev4", events.telemetry(msg))
        st.on_command(vid, msg.header.t_sim, sw)


@pytest.mark.parametrize(("expected", "yaw", "anomalous"), [(Maneuver.LEFT, 0.3, False), (Maneuver.LEFT, -0.3, True),
                                                             (Maneuver.RIGHT, -0.3, False)])
def test_paper_rule_on_the_window_anchored_at_the_turn_start(expected: Maneuver, yaw: float, anomalous: bool) -> None:
    clf = RecordingClassifier()
    st = TurnSignatureStage({"D": clf})
    _drive(st, "v1", range(30), yaw)
    st.approach("v1", _it(expected), t_sim=3.0)
    _drive(st, "v1", range(30, 34), yaw, sw=5.0)  # still straight
    _drive(st, "v1", range(34, 40), yaw, sw=90.0)  # the operator starts turning at t=3.5
    assert st.flush() == []  # the window (from 2 s before the turn start, 40 samples) is not complete yet
    _drive(st, "v1", range(40, 60), yaw, sw=90.0)
    (v,) = st.flush()
    assert v.anomalous is anomalous
    assert v.t_center == pytest.approx(3.5)
    assert v.t_decided == pytest.approx(3.5 + (40 - 20 - 1) * 0.1)  # window 40, lead 2 s = 20 samples
    assert clf.calls == [(1, 40, len(feature_names("D")))]


def test_windows_of_all_vehicles_go_in_one_batch() -> None:
    clf = RecordingClassifier()
    st = TurnSignatureStage({"D": clf})
    for vid in ("a", "b", "c"):
        _drive(st, vid, range(30), 0.2)
        st.approach(vid, _it(Maneuver.LEFT), t_sim=3.0)
        _drive(st, vid, range(30, 32), 0.2, sw=0.0)
        _drive(st, vid, range(32, 60), 0.2, sw=90.0)
    verdicts = st.flush()
    assert sorted(v.vehicle_id for v in verdicts) == ["a", "b", "c"]
    assert len(clf.calls) == 1 and clf.calls[0][0] == 3


def test_straight_intersections_and_unknown_configs_are_not_classified() -> None:
    clf = RecordingClassifier()
    st = TurnSignatureStage({"D": clf})
    _drive(st, "v1", range(40), 0.0)
    for seq in range(40):
        st.on_telemetry("v2", "ev1", events.telemetry(_tlm("v2", seq, 0.0)))  # no model B loaded
    st.approach("v1", _it(Maneuver.STRAIGHT), t_sim=4.0)
    st.approach("v2", _it(Maneuver.LEFT), t_sim=4.0)
    _drive(st, "v1", range(40, 42), 0.0, sw=0.0)
    _drive(st, "v1", range(42, 80), 0.0, sw=90.0)
    assert st.flush() == [] and clf.calls == []


class FailingClassifier(RecordingClassifier):
    def log_proba(self, windows: npt.ArrayLike) -> npt.NDArray[np.float32]:
        raise RuntimeError("model call failed")


def test_a_failing_model_call_keeps_the_other_feature_sets_verdicts() -> None:
    st = TurnSignatureStage({"D": RecordingClassifier(), "B": FailingClassifier()}, {"ev4": "D", "ev1": "B"})
    for vid, config in (("four", "ev4"), ("one", "ev1")):
        for seq in range(60):
            msg = _tlm(vid, seq, 0.2)
            if config == "ev1":
                del msg.motors[1:]
            st.on_telemetry(vid, config, events.telemetry(msg))
            if seq == 30:
                st.approach(vid, _it(Maneuver.LEFT), t_sim=msg.header.t_sim)
            st.on_command(vid, msg.header.t_sim, 90.0 if seq >= 32 else 0.0)
    errors: list[tuple[str, BaseException]] = []
    verdicts = st.flush(on_error=lambda where, exc: errors.append((where, exc)))
    assert [v.vehicle_id for v in verdicts] == ["four"]
    assert [(w, str(e)) for w, e in errors] == [("check.turn_signature", "model call failed")]


def test_features_of_values_beyond_float32_are_rejected_without_a_warning() -> None:
    msg = _tlm("v1", 1, 1e300)  # pytest turns a numpy overflow warning into an error
    with pytest.raises(ValueError, match="non-finite"):
        telemetry_features(events.telemetry(msg), "D")


class ShapeCheckingClassifier(RecordingClassifier):
    """A classifier for one feature set: refuses windows of another width, as the ONNX models do."""

    def __init__(self, feature_set: str) -> None:
        super().__init__()
        self.width = len(feature_names(feature_set))

    def log_proba(self, windows: npt.ArrayLike) -> npt.NDArray[np.float32]:
        w = np.asarray(windows)
        if w.shape[2] != self.width:
            raise ValueError(f"windows must have width {self.width}, got {w.shape}")
        self.calls.append(w.shape)
        return np.tile(np.array([-0.1, -3.0, -5.0], dtype=np.float32), (w.shape[0], 1))


def test_a_window_built_before_a_config_change_is_judged_by_its_own_model() -> None:
    """A ready window of feature set D, then telemetry of another drivetrain (a config change: the attacker
    writes that field) before the flush: the window goes to D's model, never to the new set's."""
    d, c = ShapeCheckingClassifier("D"), ShapeCheckingClassifier("C")
    st = TurnSignatureStage({"D": d, "C": c})
    _drive(st, "v1", range(30), 0.2)
    st.approach("v1", _it(Maneuver.LEFT), t_sim=3.0)
    _drive(st, "v1", range(30, 32), 0.2, sw=0.0)
    _drive(st, "v1", range(32, 52), 0.2, sw=90.0)  # the window is complete: waiting for the flush
    msg = _tlm("v1", 52, 0.2)
    msg.config = tod_pb2.DRIVETRAIN_CONFIG_EV2
    del msg.motors[2:]
    st.on_telemetry("v1", "ev2", events.telemetry(msg))
    errors: list[tuple[str, BaseException]] = []
    (v,) = st.flush(on_error=lambda where, exc: errors.append((where, exc)))
    assert errors == [] and v.predicted == "lt"
    assert d.calls == [(1, 40, len(feature_names("D")))] and c.calls == []


class UturnClassifier(RecordingClassifier):
    """Calls every window a U-turn with near certainty (as the shipped LSTMs call a van crawling into a
    junction on ice, on the adverse day)."""

    def log_proba(self, windows: npt.ArrayLike) -> npt.NDArray[np.float32]:
        w = np.asarray(windows)
        self.calls.append(w.shape)
        lp = np.tile(np.array([-8.0, -8.5, -0.0003], dtype=np.float32), (w.shape[0], 1))
        lp[:, 0] = -5.0  # lt is more probable than rt, less than ut
        return lp


@pytest.mark.parametrize(("yaw", "anomalous"), [(0.05, False), (-0.05, False), (0.8, True)])
def test_a_uturn_verdict_needs_a_uturns_heading_change_in_the_window(yaw: float, anomalous: bool) -> None:
    """40 samples at 0.05 rad/s turn the van by 11 deg: that window shows no U-turn, so the expected left turn
    is compared with the right turn only (more probable: no alarm); at 0.8 rad/s (183 deg) the U-turn verdict
    stands and the paper's rule raises it."""
    st = TurnSignatureStage({"D": UturnClassifier()})
    _drive(st, "v1", range(30), yaw)
    st.approach("v1", _it(Maneuver.LEFT), t_sim=3.0)
    _drive(st, "v1", range(30, 34), yaw, sw=5.0)
    _drive(st, "v1", range(34, 60), yaw, sw=90.0)
    (v,) = st.flush()
    assert v.predicted == "ut" and v.anomalous is anomalous
