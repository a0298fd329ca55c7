"""Feature rows from Telemetry, and the shipped ONNX turn classifiers against their model cards (no torch)."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from tod_detector import events, features
from tod_detector.features import CONFIG_FEATURE_SET, FEATURE_SETS, RAW_FIELDS, feature_names, select
from tod_detector.turn_model import CLASSES, ModelCard, TurnClassifier, shipped, shipped_paths
from tod_lab.maneuvers import maneuver_spec
from tod_lab.simulate import simulate
from tod_proto import tod_pb2


def _telemetry(config: str, seconds: float = 3.0) -> list[tod_pb2.Telemetry]:
    spec = maneuver_spec(np.random.default_rng(7), "lt", config, max_t_s=seconds)  # type: ignore[arg-type]
    return simulate(spec).telemetry


def test_feature_sets_are_the_papers() -> None:
    assert feature_names("A") == ["steering_wheel_deg", "accelerator_pct", "brake_pct"]
    assert CONFIG_FEATURE_SET == {"ev1": "B", "ev2": "C", "ev4": "D"}
    for s, n_motors in (("B", 1), ("C", 2), ("D", 4)):
        names = feature_names(s)
        assert len(names) == 9 + 3 * n_motors
        assert not set(names) & {"steering_wheel_deg", "accelerator_pct", "brake_pct", "heading_rad"}
        assert names[-3:] == [f"m{n_motors - 1}_speed_rpm", f"m{n_motors - 1}_torque_nm", f"m{n_motors - 1}_power_w"]
    assert set(FEATURE_SETS) == {"A", "B", "C", "D"}
    with pytest.raises(ValueError, match="unknown feature set"):
        feature_names("E")


@pytest.mark.parametrize("config", ["ev1", "ev2", "ev4"])
def test_rows_from_telemetry(config: str) -> None:
    msgs = _telemetry(config)
    msg = msgs[-1]
    s = CONFIG_FEATURE_SET[config]
    row = features.telemetry_features(events.telemetry(msg), s)
    assert row.dtype == np.float32 and row.shape == (len(feature_names(s)),)
    names = feature_names(s)
    assert row[names.index("velocity_mps")] == np.float32(msg.velocity_mps)
    assert row[names.index("yaw_rate_radps")] == np.float32(msg.yaw_rate_radps)
    last = len(msg.motors) - 1
    assert row[names.index(f"m{last}_torque_nm")] == np.float32(msg.motors[last].torque_nm)
    a = features.telemetry_features(events.telemetry(msg), "A")
    assert a.tolist() == [np.float32(msg.steering_wheel_deg), np.float32(msg.accelerator_pct),
                          np.float32(msg.brake_pct)]
    raw = features.telemetry_features_batch([events.telemetry(m) for m in msgs], "RAW")
    assert raw.shape == (len(msgs), len(RAW_FIELDS))
    np.testing.assert_array_equal(select(raw, s),
                                  features.telemetry_features_batch([events.telemetry(m) for m in msgs], s))
    if config == "ev1":
        with pytest.raises(ValueError, match="needs 4 motors"):
            features.telemetry_features(events.telemetry(msg), "D")


def test_non_finite_is_rejected() -> None:
    msg = tod_pb2.Telemetry()
    msg.CopyFrom(_telemetry("ev4", 1.0)[-1])
    msg.ay_mps2 = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        features.telemetry_features(events.telemetry(msg), "D")
    assert np.isfinite(features.telemetry_features(events.telemetry(msg), "A")).all()  # A does not use ay


@pytest.mark.parametrize("feature_set", ["A", "B", "C", "D"])
def test_shipped_card_matches_model(feature_set: str) -> None:
    onnx_path, card_path = shipped_paths(feature_set)
    assert onnx_path.stat().st_size < 1_000_000
    card = ModelCard.read(card_path)
    assert card.onnx_sha256 == hashlib.sha256(onnx_path.read_bytes()).hexdigest()
    assert card.features == feature_names(feature_set) and card.classes == list(CLASSES)
    assert json.loads(card_path.read_text())["window"] == card.window == 100
    clf = shipped(feature_set)
    inp, out = clf.session.get_inputs()[0], clf.session.get_outputs()[0]
    assert inp.shape[2] == len(card.features) and out.shape[1] == 3
    assert not isinstance(inp.shape[0], int) and not isinstance(inp.shape[1], int)  # batch and time dynamic
    for c in CLASSES:
        assert card.metrics["per_class"][c]["support"] > 0
    if feature_set == "D":  # the target for the shipped model, measured on held-out clean data
        assert min(card.metrics["per_class"][c]["accuracy"] for c in CLASSES) >= 0.95


@pytest.mark.parametrize("feature_set", ["A", "D"])
def test_batched_windows_equal_single_windows(feature_set: str) -> None:
    clf = shipped(feature_set)
    rng = np.random.default_rng(0)
    mean = np.asarray(clf.card.norm_mean, dtype=np.float32)
    std = np.asarray(clf.card.norm_std, dtype=np.float32)
    for w in (60, 100, 140):
        x = (mean + std * rng.standard_normal((7, w, clf.n_features))).astype(np.float32)
        batched = clf.log_proba(x)
        assert batched.shape == (7, 3)
        np.testing.assert_allclose(np.exp(batched).sum(axis=1), 1.0, atol=1e-5)
        single = np.concatenate([clf.log_proba(x[i : i + 1]) for i in range(7)])
        np.testing.assert_allclose(batched, single, rtol=1e-5, atol=1e-5)
        assert clf.predict(x) == [CLASSES[int(i)] for i in np.argmax(single, axis=1)]


def test_classifier_rejects_bad_windows() -> None:
    clf = shipped("A")
    with pytest.raises(ValueError, match="shape"):
        clf.log_proba(np.zeros((2, 100, 4), dtype=np.float32))
    with pytest.raises(ValueError, match="shape"):
        clf.log_proba(np.zeros((100, 3), dtype=np.float32))
    bad = np.zeros((1, 100, 3), dtype=np.float32)
    bad[0, 5, 1] = np.inf
    with pytest.raises(ValueError, match="non-finite"):
        clf.log_proba(bad)


def test_card_validation() -> None:
    _, card_path = shipped_paths("B")
    doc = json.loads(card_path.read_text())
    with pytest.raises(ValueError, match="classes"):
        ModelCard.model_validate({**doc, "classes": ["rt", "lt", "ut"]})
    with pytest.raises(ValueError, match="features"):
        ModelCard.model_validate({**doc, "features": doc["features"][::-1]})
    with pytest.raises(ValueError, match="norm_std"):
        ModelCard.model_validate({**doc, "norm_std": [0.0] * len(doc["features"])})
    with pytest.raises(ValueError):
        TurnClassifier.load(shipped_paths("A")[0], card_path)  # an A model with a B card
