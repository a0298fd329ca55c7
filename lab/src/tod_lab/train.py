"""``tod train``: the PCADS-PI LSTM turn classifiers (lt/rt/ut), one per feature set, exported to ONNX.

Training only (this is the one module that imports torch; the detector runs the
exported ONNX with onnxruntime, see ``tod_detector.turn_model``).

- ``B``, ``C``, ``D`` are trained on the clean ``train`` split of ``ev1``,
  ``ev2`` and ``ev4`` respectively; ``A`` (the executed ToD inputs, which
  hardly depend on the drivetrain) on the clean ``train`` splits of all three
  configurations, so that one A model serves every vehicle.
- Inputs are normalized per feature with the training windows' mean and std
  (stored in the model card); windows are 100 samples (10 s) anchored at the
  turn start, augmented with fixed shifts of -2..+2 s so that the streaming
  detector's sliding windows need not hit the anchor exactly.
- Deterministic: ``torch.manual_seed``, ``torch.use_deterministic_algorithms``,
  one thread by default, a seeded shuffle; the same data and parameters give
  the same ONNX bytes.
- Metrics (Table 3 of the paper: one-vs-rest accuracy, precision, recall, F1
  per class) on the clean held-out ``test`` split(s) of the same configurations.
"""

from __future__ import annotations

import hashlib
import time
import warnings
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn
from rich.table import Table
from torch import nn

from tod_detector.features import feature_names
from tod_detector.turn_model import CLASSES, INPUT_NAME, OUTPUT_NAME, ModelCard, TurnClassifier
from tod_lab.dataset import Dataset, code_version, created_stamp, load, manifest_sha256

#: Which configurations' clean data each feature set is trained and tested on.
SET_CONFIGS: dict[str, tuple[str, ...]] = {"A": ("ev1", "ev2", "ev4"), "B": ("ev1",), "C": ("ev2",), "D": ("ev4",)}
OPSET = 17
#: The paper's Table 3, LSTM rows (accuracy, precision, recall, F1).
PAPER_LSTM: dict[str, tuple[float, float, float, float]] = {
    "lt": (0.99, 0.99, 0.99, 0.99),
    "rt": (0.95, 0.99, 0.89, 0.94),
    "ut": (0.95, 0.83, 0.99, 0.91),
}


@dataclass(frozen=True)
class TrainParams:
    seed: int = 0
    epochs: int = 30
    hidden: int = 32
    layers: int = 1
    lr: float = 5e-3
    batch: int = 32
    threads: int = 1
    #: Window shifts (ticks) used as augmentation; 0 is the anchored window.
    shifts: tuple[int, ...] = (-20, -10, 0, 10, 20)
    #: Suggested streaming stride written to the card (ticks).
    stride: int = 10
    grad_clip: float = 1.0


DEFAULTS = TrainParams()


class TurnLSTM(nn.Module):
    """LSTM over normalized ``(batch, time, F)`` windows -> log-probabilities ``(batch, 3)``."""

    def __init__(self, n_features: int, hidden: int = 32, layers: int = 1) -> None:
        super().__init__()
        self.lstm = nn.LSTM(n_features, hidden, num_layers=layers, batch_first=True)
        self.head = nn.Linear(hidden, len(CLASSES))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out, _ = self.lstm(x)
        return torch.log_softmax(self.head(out[:, -1, :]), dim=-1)


@dataclass
class SetResult:
    feature_set: str
    configs: tuple[str, ...]
    card: ModelCard
    onnx_path: Path
    card_path: Path
    train_s: float
    model: TurnLSTM | None = field(default=None, repr=False)


def set_determinism(seed: int, threads: int) -> None:
    torch.manual_seed(seed)
    torch.use_deterministic_algorithms(True)
    torch.set_num_threads(threads)


def windows_for(ds: Dataset | Sequence[Dataset], configs: tuple[str, ...], split: str, feature_set: str,
                shifts: tuple[int, ...] = (0,)) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.int64]]:
    """The windows and labels of ``split`` for ``configs``, from one dataset or several (concatenated;
    a dataset without samples of a configuration's split contributes none)."""
    xs, ys = [], []
    for d in ([ds] if isinstance(ds, Dataset) else ds):
        for c in configs:
            if c not in d.configs:
                continue
            sp = d.split(c, split)
            if not len(sp.labels):
                continue
            for s in shifts:
                xs.append(sp.windows(feature_set, shift=s))
                ys.append(sp.labels.astype(np.int64))
    if not xs:
        raise ValueError(f"no {split} samples of {'+'.join(configs)} in the dataset(s)")
    return np.concatenate(xs), np.concatenate(ys)


def norm_stats(x: npt.NDArray[np.float32]) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    flat = x.reshape(-1, x.shape[-1]).astype(np.float64)
    mean = flat.mean(axis=0)
    std = np.maximum(flat.std(axis=0), 1e-6)
    return mean, std


def fit(x: npt.NDArray[np.float32], y: npt.NDArray[np.int64], params: TrainParams,
        on_epoch: Any = None) -> TurnLSTM:
    """Train a :class:`TurnLSTM` on already-normalized windows (deterministic for a given seed)."""
    set_determinism(params.seed, params.threads)
    model = TurnLSTM(x.shape[-1], params.hidden, params.layers)
    opt = torch.optim.Adam(model.parameters(), lr=params.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=params.epochs)
    xt, yt = torch.from_numpy(np.ascontiguousarray(x)), torch.from_numpy(y)
    gen = torch.Generator().manual_seed(params.seed)
    loss_fn = nn.NLLLoss()
    for epoch in range(params.epochs):
        model.train()
        order = torch.randperm(len(xt), generator=gen)
        total = 0.0
        for k in range(0, len(order), params.batch):
            idx = order[k : k + params.batch]
            opt.zero_grad()
            loss = loss_fn(model(xt[idx]), yt[idx])
            loss.backward()
            nn.utils.clip_grad_norm_(model.parameters(), params.grad_clip)
            opt.step()
            total += float(loss.detach()) * len(idx)
        sched.step()
        if on_epoch is not None:
            on_epoch(epoch, total / len(order))
    model.eval()
    return model


def predict_log_proba(model: TurnLSTM, x: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
    with torch.no_grad():
        out: npt.NDArray[np.float32] = model(torch.from_numpy(np.ascontiguousarray(x))).numpy()
    return out


def metrics(y_true: npt.NDArray[np.int64], y_pred: npt.NDArray[np.int64]) -> dict[str, Any]:
    """Table 3 metrics: per class one-vs-rest accuracy, precision, recall, F1; overall accuracy; confusion."""
    n = len(y_true)
    per: dict[str, dict[str, float]] = {}
    for k, c in enumerate(CLASSES):
        tp = int(np.sum((y_pred == k) & (y_true == k)))
        fp = int(np.sum((y_pred == k) & (y_true != k)))
        fn = int(np.sum((y_pred != k) & (y_true == k)))
        tn = n - tp - fp - fn
        prec = tp / (tp + fp) if tp + fp else 0.0
        rec = tp / (tp + fn) if tp + fn else 0.0
        f1 = 2 * prec * rec / (prec + rec) if prec + rec else 0.0
        per[c] = {"accuracy": round((tp + tn) / n, 4) if n else 0.0, "precision": round(prec, 4),
                  "recall": round(rec, 4), "f1": round(f1, 4), "support": tp + fn}
    conf = [[int(np.sum((y_true == i) & (y_pred == j))) for j in range(len(CLASSES))] for i in range(len(CLASSES))]
    return {"per_class": per, "accuracy": round(float(np.mean(y_true == y_pred)), 4) if n else 0.0,
            "n": n, "confusion": conf}


def export_onnx(model: TurnLSTM, path: Path, n_features: int, window: int) -> bytes:
    """Export with a batch-2 dummy and dynamic batch and time axes (batch 1 would freeze the axis)."""
    model.eval()
    dummy = torch.zeros(2, window, n_features)
    with warnings.catch_warnings():
        # the TorchScript exporter is deprecated in favour of dynamo (which needs onnxscript) and warns about
        # LSTMs exported with batch != 1; the parity tests check batch sizes 1, 2, 7 and several lengths
        warnings.simplefilter("ignore")
        torch.onnx.export(model, (dummy,), str(path), input_names=[INPUT_NAME], output_names=[OUTPUT_NAME],
                          dynamic_axes={INPUT_NAME: {0: "batch", 1: "time"}, OUTPUT_NAME: {0: "batch"}},
                          opset_version=OPSET, dynamo=False)
    return path.read_bytes()


def _accuracy(clf: TurnClassifier, x: npt.NDArray[np.float32], y: npt.NDArray[np.int64]) -> float:
    return float(metrics(y, np.argmax(clf.log_proba(x), axis=1))["accuracy"])


def _manifests_sha256(data_dirs: Sequence[Path]) -> str:
    """One dataset: its manifest's SHA-256; several: the SHA-256 of their hashes, comma-joined in order."""
    hashes = [manifest_sha256(d) for d in data_dirs]
    return hashes[0] if len(hashes) == 1 else hashlib.sha256(",".join(hashes).encode()).hexdigest()


def train_set(ds: Dataset | Sequence[Dataset], data_dir: Path | Sequence[Path], out_dir: Path, feature_set: str,
              params: TrainParams, progress: Progress | None = None, keep_model: bool = False) -> SetResult:
    """Train one feature set on the train split of one dataset or several (e.g. a ``spread`` and an
    ``adverse`` one: a fleet's classifier learns every weather it will drive in); the test metrics are
    over all their test splits, and per plant profile."""
    dss = [ds] if isinstance(ds, Dataset) else list(ds)
    dirs = [data_dir] if isinstance(data_dir, Path) else list(data_dir)
    configs = tuple(c for c in SET_CONFIGS[feature_set] if any(c in d.configs for d in dss))
    if not configs:
        raise ValueError(f"the dataset has none of the configurations of feature set {feature_set}: "
                         f"{SET_CONFIGS[feature_set]}")
    windows = {int(d.manifest["window"]["length"]) for d in dss}
    if len(windows) != 1:
        raise ValueError(f"the datasets' windows differ in length: {sorted(windows)}")
    t0 = time.perf_counter()
    x0, _ = windows_for(dss, configs, "train", feature_set)
    mean, std = norm_stats(x0)
    xtr, ytr = windows_for(dss, configs, "train", feature_set, params.shifts)
    xtr = ((xtr - mean) / std).astype(np.float32)
    task = None
    if progress is not None:
        task = progress.add_task(f"{feature_set} on {'+'.join(configs)} ({len(xtr)} windows)", total=params.epochs)

    def on_epoch(epoch: int, loss: float) -> None:
        if progress is not None and task is not None:
            progress.update(task, advance=1, description=f"{feature_set} on {'+'.join(configs)} loss {loss:.3f}")

    model = fit(xtr, ytr, params, on_epoch)
    train_s = time.perf_counter() - t0
    window = windows.pop()
    out_dir.mkdir(parents=True, exist_ok=True)
    onnx_path = out_dir / f"turn-{feature_set}.onnx"
    card_path = out_dir / f"turn-{feature_set}.json"
    data = export_onnx(model, onnx_path, x0.shape[-1], window)
    # metrics from the exported model through the detector's own runtime class
    feats = feature_names(feature_set)
    card = ModelCard(
        name=f"pcads-pi-turn-{feature_set}",
        feature_set=feature_set,
        features=feats,
        norm_mean=[float(v) for v in mean],
        norm_std=[float(v) for v in std],
        window=window,
        stride=params.stride,
        sample_rate_hz=float(dss[0].manifest.get("sample_rate_hz", 10.0)),
        classes=list(CLASSES),
        architecture={"type": "lstm", "input": len(feats), "hidden": params.hidden, "layers": params.layers,
                      "head": "linear(hidden, 3) on the last time step, log_softmax", "opset": OPSET,
                      "input_layout": "(batch, time, features), normalized; batch and time dynamic"},
        training={**{k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(params).items()},
                  "optimizer": "adam + cosine lr", "loss": "nll", "configs": list(configs), "split": "train",
                  "windows": len(xtr), "seconds": round(train_s, 1), "torch": torch.__version__,
                  "datasets": [{"plant": str(d.manifest.get("plant", "nominal")), "seed": d.manifest.get("seed"),
                                "manifest_sha256": manifest_sha256(p)} for d, p in zip(dss, dirs, strict=True)]},
        metrics={},
        seed=params.seed,
        code_version=code_version(),
        data_manifest_sha256=_manifests_sha256(dirs),
        onnx_sha256=hashlib.sha256(data).hexdigest(),
        created=created_stamp(),
    )
    card.write(card_path)
    clf = TurnClassifier.load(onnx_path, card_path)
    xte, yte = windows_for(dss, configs, "test", feature_set)
    m = metrics(yte, np.argmax(clf.log_proba(xte), axis=1))
    m["split"] = "test"
    m["configs"] = list(configs)
    per_config = {}
    for c in configs:
        xc, yc = windows_for(dss, (c,), "test", feature_set)
        per_config[c] = metrics(yc, np.argmax(clf.log_proba(xc), axis=1))["accuracy"]
    m["accuracy_by_config"] = per_config
    if len(dss) > 1:
        m["accuracy_by_plant"] = {str(d.manifest.get("plant", "nominal")): _accuracy(
            clf, *windows_for(d, configs, "test", feature_set)) for d in dss}
    shifted = {}
    for s in (-20, -10, 10, 20):
        xs, ys = windows_for(dss, configs, "test", feature_set, (s,))
        shifted[str(s)] = metrics(ys, np.argmax(clf.log_proba(xs), axis=1))["accuracy"]
    m["accuracy_by_shift_ticks"] = shifted
    card = card.model_copy(update={"metrics": m})
    card.write(card_path)
    return SetResult(feature_set, configs, card, onnx_path, card_path, train_s, model if keep_model else None)


def train_all(data_dir: str | Path | Sequence[str | Path], out_dir: str | Path, sets: list[str] | None = None,
              params: TrainParams = DEFAULTS, *, progress: bool = False, console: Console | None = None,
              keep_models: bool = False) -> list[SetResult]:
    """Every feature set (or ``sets``) on one dataset directory or several (their train splits together)."""
    dirs = [Path(data_dir)] if isinstance(data_dir, str | Path) else [Path(d) for d in data_dir]
    dss = [load(d) for d in dirs]
    if not sets:  # every set the datasets have a configuration for
        sets = [s for s, cfgs in SET_CONFIGS.items() if any(c in d.configs for d in dss for c in cfgs)]
    results: list[SetResult] = []
    bar = Progress("[progress.description]{task.description}", BarColumn(), MofNCompleteColumn(),
                   TimeElapsedColumn(), console=console or Console(stderr=True), disable=not progress)
    with bar:
        for s in sets:
            results.append(train_set(dss, dirs, Path(out_dir), s, params, bar, keep_models))
    return results


def table3(results: list[SetResult] | list[ModelCard]) -> Table:
    """The paper's Table 3 shape (per class accuracy, precision, recall, F1) per feature set, paper LSTM beside."""
    t = Table(title="Turn classification, clean held-out maneuvers (paper Table 3 shape)")
    for col in ("set", "data", "class", "n", "acc", "prec", "rec", "F1", "paper LSTM a/p/r/F1"):
        t.add_column(col, justify="left" if col in ("set", "data", "class") else "right")
    for r in results:
        card = r.card if isinstance(r, SetResult) else r
        per = card.metrics.get("per_class", {})
        for c in CLASSES:
            v = per.get(c, {})
            first = c == CLASSES[0]
            t.add_row(card.feature_set if first else "", "+".join(card.training.get("configs", [])) if first else "",
                      c, str(v.get("support", "")),
                      *(f"{v.get(k, float('nan')):.2f}" for k in ("accuracy", "precision", "recall", "f1")),
                      " ".join(f"{x:.2f}" for x in PAPER_LSTM[c]), end_section=c == CLASSES[-1])
    return t
