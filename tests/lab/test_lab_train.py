"""`tod train` smoke test on a tiny set: deterministic training, ONNX export, parity with onnxruntime."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tod_detector.turn_model import CLASSES, ModelCard, TurnClassifier
from tod_lab import dataset, train
from tod_lab.cli import train_main

TINY = train.TrainParams(epochs=3, hidden=6, batch=4, shifts=(-10, 0, 10))


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("tiny")
    dataset.generate(out, seed=11, counts={"lt": 2, "rt": 2, "ut": 2}, configs=["ev4"],
                     test_counts={"lt": 1, "rt": 1, "ut": 1}, attacks_per_set=0)
    return out


@pytest.fixture(scope="module")
def trained(data_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> list[train.SetResult]:
    return train.train_all(data_dir, tmp_path_factory.mktemp("models"), ["A", "D"], TINY, keep_models=True)


def test_exports_onnx_and_a_card(trained: list[train.SetResult], data_dir: Path) -> None:
    assert [r.feature_set for r in trained] == ["A", "D"]  # A falls back to the configurations the data has
    for r in trained:
        card = ModelCard.read(r.card_path)
        assert card == r.card
        assert card.data_manifest_sha256 == dataset.manifest_sha256(data_dir)
        assert card.training["configs"] == ["ev4"] and card.window == 100 and card.seed == 0
        assert set(card.metrics["per_class"]) == set(CLASSES) and card.metrics["n"] == 3
        assert r.onnx_path.stat().st_size < 1_000_000


@pytest.mark.parametrize("batch", [1, 2, 7])
@pytest.mark.parametrize("length", [60, 100, 140])
def test_onnx_parity_with_torch(trained: list[train.SetResult], batch: int, length: int) -> None:
    rng = np.random.default_rng(batch * 1000 + length)
    for r in trained:
        assert r.model is not None
        clf = TurnClassifier.load(r.onnx_path, r.card_path)
        mean = np.asarray(r.card.norm_mean, dtype=np.float32)
        std = np.asarray(r.card.norm_std, dtype=np.float32)
        x = (mean + std * rng.standard_normal((batch, length, clf.n_features))).astype(np.float32)
        ref = train.predict_log_proba(r.model, clf.normalize(x))
        got = clf.log_proba(x)
        assert got.shape == (batch, 3)
        np.testing.assert_allclose(got, ref, rtol=1e-4, atol=1e-5)


def test_batched_equals_single_window(trained: list[train.SetResult]) -> None:
    r = trained[1]
    clf = TurnClassifier.load(r.onnx_path, r.card_path)
    x = np.random.default_rng(5).normal(size=(5, 100, clf.n_features)).astype(np.float32)
    x = x * np.asarray(r.card.norm_std, dtype=np.float32) + np.asarray(r.card.norm_mean, dtype=np.float32)
    single = np.concatenate([clf.log_proba(x[i : i + 1]) for i in range(len(x))])
    np.testing.assert_allclose(clf.log_proba(x), single, rtol=1e-5, atol=1e-5)


def test_training_is_deterministic(data_dir: Path, trained: list[train.SetResult], tmp_path: Path) -> None:
    assert train_main(["--data", str(data_dir), "--out", str(tmp_path), "--sets", "D", "--epochs", "3",
                       "--hidden", "6", "--batch", "4", "--quiet"]) == 0
    # same data and parameters -> same ONNX bytes (the fixture used extra shifts, so retrain it that way)
    again = train.train_all(data_dir, tmp_path / "again", ["D"], TINY)[0]
    assert again.onnx_path.read_bytes() == trained[1].onnx_path.read_bytes()
    assert again.card.onnx_sha256 == trained[1].card.onnx_sha256


def test_metrics_are_table3_shaped() -> None:
    y = np.array([0, 0, 1, 1, 2, 2])
    p = np.array([0, 1, 1, 1, 2, 0])
    m = train.metrics(y, p)
    assert m["accuracy"] == pytest.approx(4 / 6, abs=1e-4)
    assert m["per_class"]["lt"] == {"accuracy": pytest.approx(4 / 6, abs=1e-4), "precision": 0.5, "recall": 0.5,
                                    "f1": 0.5, "support": 2}
    assert m["per_class"]["rt"]["precision"] == pytest.approx(2 / 3, abs=1e-4) and m["per_class"]["rt"]["recall"] == 1
    assert m["confusion"] == [[1, 1, 0], [0, 2, 0], [1, 0, 1]]


def test_training_on_two_datasets_uses_both_train_splits(data_dir: Path, tmp_path: Path) -> None:
    """A fleet's classifier learns every weather it drives in: `tod train --data spread/ --data adverse/`."""
    other = tmp_path / "adverse"
    dataset.generate(other, seed=12, counts={"lt": 1, "rt": 1, "ut": 1}, configs=["ev4"],
                     test_counts={"lt": 1, "rt": 1, "ut": 1}, attacks_per_set=0, plant="adverse")
    assert train_main(["--data", str(data_dir), "--data", str(other), "--out", str(tmp_path / "m"), "--sets", "D",
                       "--epochs", "2", "--hidden", "6", "--batch", "4", "--quiet"]) == 0
    card = ModelCard.read(tmp_path / "m" / "turn-D.json")
    one = train.train_all(data_dir, tmp_path / "one", ["D"], train.TrainParams(epochs=2, hidden=6, batch=4))[0].card
    assert card.training["windows"] == one.training["windows"] * 9 // 6  # 6 + 3 train samples, same shifts
    assert [d["plant"] for d in card.training["datasets"]] == ["nominal", "adverse"]
    assert card.data_manifest_sha256 not in (dataset.manifest_sha256(data_dir), dataset.manifest_sha256(other))
    assert card.metrics["n"] == 6 and set(card.metrics["accuracy_by_plant"]) == {"nominal", "adverse"}
