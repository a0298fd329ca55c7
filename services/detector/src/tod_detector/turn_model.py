"""The PCADS-PI turn classifier at run time: an ONNX LSTM plus its model card (numpy + onnxruntime, no torch).

The ONNX graph takes *normalized* windows ``x`` of shape ``(batch, time, F)``
(float32; both axes dynamic) and returns ``log_proba`` of shape ``(batch, 3)``:
log-probabilities of the classes in :attr:`ModelCard.classes` order
(``lt, rt, ut``). :meth:`TurnClassifier.log_proba` applies the card's
normalization (``(x - mean) / std``, per feature) and runs the whole batch in
one ``session.run``.

Models are trained by ``tod train`` (``tod_lab.train``); the shipped ones live
in this package under ``models/turn-<set>.onnx`` with ``turn-<set>.json``.
"""

from __future__ import annotations

import math
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import onnxruntime as ort
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from tod_detector.features import FEATURE_SETS, feature_names

CLASSES: tuple[str, ...] = ("lt", "rt", "ut")
CARD_SCHEMA = "tod-turn-model-card/1"
INPUT_NAME = "x"
OUTPUT_NAME = "log_proba"


class ModelCard(BaseModel):
    """What a model is, how to feed it and how good it was (``turn-<set>.json``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    card_schema: str = CARD_SCHEMA
    name: str
    feature_set: str
    #: Column names in input order (must equal the feature set's list in tod_detector.features).
    features: list[str]
    #: Per-feature normalization: the model sees ``(x - mean) / std``.
    norm_mean: list[float]
    norm_std: list[float]
    #: Nominal window length in samples (the model accepts any length; it was trained on this).
    window: int = Field(gt=0)
    #: Suggested sliding-window stride in samples for streaming use.
    stride: int = Field(gt=0)
    sample_rate_hz: float = Field(gt=0.0)
    classes: list[str]
    input_name: str = INPUT_NAME
    output_name: str = OUTPUT_NAME
    #: Architecture and training hyper-parameters (informative).
    architecture: dict[str, Any] = Field(default_factory=dict)
    training: dict[str, Any] = Field(default_factory=dict)
    #: Held-out metrics, e.g. ``{"per_class": {"lt": {"accuracy": ...}}, "accuracy": ...}``.
    metrics: dict[str, Any] = Field(default_factory=dict)
    seed: int
    code_version: str
    data_manifest_sha256: str
    onnx_sha256: str = ""
    created: str

    @field_validator("classes")
    @classmethod
    def _classes(cls, v: list[str]) -> list[str]:
        if tuple(v) != CLASSES:
            raise ValueError(f"classes must be {list(CLASSES)} in that order, got {v}")
        return v

    @model_validator(mode="after")
    def _consistent(self) -> ModelCard:
        if self.feature_set not in FEATURE_SETS:
            raise ValueError(f"unknown feature set {self.feature_set!r}")
        if self.features != feature_names(self.feature_set):
            raise ValueError(f"features do not match feature set {self.feature_set}: {self.features}")
        n = len(self.features)
        if len(self.norm_mean) != n or len(self.norm_std) != n:
            raise ValueError(f"norm_mean and norm_std must have {n} entries")
        if not all(math.isfinite(v) for v in self.norm_mean):
            raise ValueError("norm_mean must be finite")
        if not all(math.isfinite(v) and v > 0.0 for v in self.norm_std):
            raise ValueError("norm_std must be finite and positive")
        return self

    @classmethod
    def read(cls, path: str | Path) -> ModelCard:
        return cls.model_validate_json(Path(path).read_text(encoding="utf-8"))

    def to_json(self) -> str:
        return self.model_dump_json(indent=2) + "\n"

    def write(self, path: str | Path) -> None:
        Path(path).write_text(self.to_json(), encoding="utf-8")


def session_options() -> ort.SessionOptions:
    """One thread, no spinning: many small batched calls on shared cores."""
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.add_session_config_entry("session.inter_op.allow_spinning", "0")
    return so


class TurnClassifier:
    """An onnxruntime session and its card; thread-safe (``InferenceSession.run`` is)."""

    def __init__(self, session: Any, card: ModelCard) -> None:
        self.session = session
        self.card = card
        self.features = list(card.features)
        self.n_features = len(card.features)
        self.classes = list(card.classes)
        self.window = card.window
        self.stride = card.stride
        self._mean = np.asarray(card.norm_mean, dtype=np.float32)
        self._inv_std = (1.0 / np.asarray(card.norm_std, dtype=np.float64)).astype(np.float32)
        inputs = session.get_inputs()
        outputs = session.get_outputs()
        if [i.name for i in inputs] != [card.input_name] or [o.name for o in outputs] != [card.output_name]:
            raise ValueError(
                f"model I/O {[i.name for i in inputs]} -> {[o.name for o in outputs]} does not match the card "
                f"({card.input_name} -> {card.output_name})"
            )
        shape = inputs[0].shape
        if len(shape) != 3 or shape[2] != self.n_features:
            raise ValueError(f"model input shape {shape} does not match the card's {self.n_features} features")
        out_shape = outputs[0].shape
        if len(out_shape) != 2 or out_shape[1] != len(CLASSES):
            raise ValueError(f"model output shape {out_shape} is not (batch, {len(CLASSES)})")

    @property
    def feature_set(self) -> str:
        return self.card.feature_set

    @classmethod
    def load(cls, onnx_path: str | Path, card_path: str | Path) -> TurnClassifier:
        card = ModelCard.read(card_path)
        session = ort.InferenceSession(str(onnx_path), sess_options=session_options(),
                                       providers=["CPUExecutionProvider"])
        return cls(session, card)

    def normalize(self, windows: npt.ArrayLike) -> npt.NDArray[np.float32]:
        x = np.asarray(windows, dtype=np.float32)
        if x.ndim != 3 or x.shape[0] < 1 or x.shape[1] < 1 or x.shape[2] != self.n_features:
            raise ValueError(f"windows must have shape (batch>=1, time>=1, {self.n_features}), got {x.shape}")
        if not np.all(np.isfinite(x)):
            raise ValueError("windows contain non-finite values")
        out: npt.NDArray[np.float32] = np.ascontiguousarray((x - self._mean) * self._inv_std, dtype=np.float32)
        return out

    def log_proba(self, windows: npt.ArrayLike) -> npt.NDArray[np.float32]:
        """``(B, W, F)`` raw feature windows -> ``(B, 3)`` log-probabilities (lt, rt, ut), one run."""
        x = self.normalize(windows)
        (y,) = self.session.run([self.card.output_name], {self.card.input_name: x})
        out: npt.NDArray[np.float32] = np.asarray(y, dtype=np.float32)
        return out

    def predict(self, windows: npt.ArrayLike) -> list[str]:
        """The most probable class of each window."""
        lp = self.log_proba(windows)
        return [self.classes[int(i)] for i in np.argmax(lp, axis=1)]


def shipped_paths(feature_set: str) -> tuple[Path, Path]:
    """``(onnx, card)`` paths of the shipped model for ``feature_set`` (package data)."""
    if feature_set not in FEATURE_SETS:
        raise ValueError(f"unknown feature set {feature_set!r}; expected one of {sorted(FEATURE_SETS)}")
    base = resources.files("tod_detector") / "models"
    onnx_path = Path(str(base / f"turn-{feature_set}.onnx"))
    card_path = Path(str(base / f"turn-{feature_set}.json"))
    return onnx_path, card_path


def shipped(feature_set: str) -> TurnClassifier:
    """The shipped classifier for ``feature_set`` (``A``..``D``); a new session on every call."""
    onnx_path, card_path = shipped_paths(feature_set)
    if not onnx_path.is_file() or not card_path.is_file():
        raise FileNotFoundError(f"no shipped model for feature set {feature_set} at {onnx_path.parent}")
    return TurnClassifier.load(onnx_path, card_path)
