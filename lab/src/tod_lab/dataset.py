"""``tod dataset``: maneuver datasets for the PCADS-PI turn classifier, simulated in-process.

Per drivetrain configuration (ev1, ev2, ev4) the generator writes:

- ``train``: clean one-turn samples, by default the real dataset's counts
  (75 left, 78 right, 62 U-turns);
- ``test``: clean held-out samples with their own seeds (default 40 of each),
  for Table 3 and false positives;
- ``fdi1``, ``fdi2``: 30 randomly chosen ``test`` maneuvers re-simulated with
  the same seeds plus the paper's FDI on the steering (a 2 s rectangular
  pulse, the MITM's ``pulse`` profile) at injection point 1 (trigger
  ``turn_start``) or 2 (``mid_turn``), stealth off: the executed steering
  feedback and the command echo show the attack;
- ``fdi1-stealth``, ``fdi2-stealth``: the same maneuvers and magnitudes with
  stealth on (the MITM rewrites echo and steering feedback);
- ``soak``: clean full delivery missions (``--soak-hours``, default 20 vehicle-hours
  over all drivetrains), the false-alarm exposure of ``tod eval``: mission seeds from
  :data:`SOAK_MISSION_SEEDS`, the same missions on every drivetrain, simulated as
  fleets (:func:`tod_lab.simulate.simulate_fleet`) of :data:`SOAK_BATCH` vans that
  share a city (road grades, gusts, low-friction patches) and a sensor-noise stream.

Every van is drawn from its plant profile (``--plant``, default ``spread``: a fleet
distribution of payloads, tyres, steering ratios and sensor biases; ``nominal`` is
the physics core as is) and, on ``spread``/``adverse``, every driver from the
operator profiles (calm, aggressive, hesitant); the records carry both.

Attacks go through :func:`tod_lab.simulate.simulate`, i.e. the MITM's real
``Relay``/``AttackEngine``/``StealthRewriter``: one implementation of the
attack model. Magnitudes: ``|eps| ~ U[100, 250] deg`` with a sign opposing the
turn (negative for lt and ut, positive for rt; ``sign="random"`` draws it),
the same per maneuver for stealth on and off. The paper's examples (a pulse
taking the steering from ~50 deg to ~-170 deg, and -500 deg in a U-turn) are
in that range.

Every maneuver sample is a pure function of ``(seed, split, index, plant)`` and
every soak batch of ``(seed, batch, plant)``, so a generation is deterministic
whatever ``jobs`` is. The file format is described in
``lab/README.md`` and in the manifest's ``format`` entry.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import subprocess
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from datetime import UTC, datetime
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from tod_detector.features import RAW_FIELDS, select
from tod_detector.turn_model import CLASSES
from tod_lab.maneuvers import (
    POST_S,
    PRE,
    PRE_S,
    WINDOW,
    ManeuverName,
    SampleArrays,
    fdi_spec,
    maneuver_spec,
    run_sample,
    spec_from_record,
    spec_record,
    trace_arrays,
    turn_sign,
    window_start,
)
from tod_lab.simulate import SimSpec
from tod_operator_sim.mission import generate_mission
from tod_vehicle_sim.params import Config
from tod_vehicle_sim.plant import PlantProfile, check_profile

SCHEMA = "tod-maneuver-dataset/2"
#: Plant profile of ``tod dataset`` and ``tod eval`` (``--plant``).
DEFAULT_PLANT: PlantProfile = "spread"
CONFIGS: tuple[Config, ...] = ("ev1", "ev2", "ev4")
DEFAULT_COUNTS: dict[str, int] = {"lt": 75, "rt": 78, "ut": 62}
DEFAULT_TEST_COUNTS: dict[str, int] = {"lt": 40, "rt": 40, "ut": 40}
ATTACKS_PER_SET = 30
MAGNITUDE_RANGE_DEG = (100.0, 250.0)
ATTACK_DURATION_S = 2.0
ATTACK_SPLITS = ("fdi1", "fdi2", "fdi1-stealth", "fdi2-stealth")
SOAK_SPLIT = "soak"
SPLITS = ("train", "test", *ATTACK_SPLITS, SOAK_SPLIT)
#: Clean soak missions: mission seed ``s`` (the same on every drivetrain), driver seed ``s``, noise and
#: plant seed ``s + SOAK_NOISE_OFFSET``; ``tod_lab.calibrate`` keeps its seeds disjoint from these.
SOAK_MISSION_SEEDS = range(101, 10_000)
SOAK_NOISE_OFFSET = 7
DEFAULT_SOAK_HOURS = 20.0
#: Planning figure for how many missions make ``--soak-hours`` (the mean mission lasts ~175 s); the
#: manifest records the hours actually simulated.
SOAK_MISSION_S = 165.0
#: Vans per simulated soak fleet (one StepLoop, one city).
SOAK_BATCH = 32
_SOAK_KEY = 5
_SPLIT_KEY = {"train": 1, "test": 2}
_ATTACK_KEY = 3
_CONFIG_KEY = {"ev1": 1, "ev2": 2, "ev4": 4}
#: Attempts at drawing a sample whose window fits before giving up.
MAX_ATTEMPTS = 20

FORMAT = {
    "files": "<config>-<split>.npz, one per configuration and split; splits: " + ", ".join(SPLITS),
    "per_tick": {
        "raw": "float32 (N_ticks, len(fields)): telemetry as delivered, columns = fields (tod_detector.features)",
        "xy": "float32 (N_ticks, 2): GPS position in local ENU metres of the mission origin",
        "t_sim": "float64 (N_ticks,): simulation time, s",
        "sent": "float32 (N_ticks, 3): steering_wheel_deg, accelerator_pct, brake_pct as the operator sent them",
        "delivered": "float32 (N_ticks, 3): the same as the MITM delivered them to the vehicle",
        "attacked": "bool (N_ticks,): the relay modified this tick's command (ground truth)",
    },
    "per_sample": {
        "offsets": "int64 (N+1,): sample i is ticks offsets[i]:offsets[i+1]",
        "label": "int8 (N,): index into classes, -1 for soak missions",
        "win_start": "int32 (N,): first tick of the classification window, relative to the sample",
        "anchor": "int32 (N,): injection point 1 (turn start of the sent steering), relative to the sample",
        "attack_start": "int32 (N,): first attacked tick relative to the sample, -1 for clean samples",
        "magnitude_deg": "float32 (N,): attack eps, NaN for clean samples",
        "twin": "int32 (N,): index of the clean twin in the config's test split, -1 for clean samples",
        "completed": "bool (N,): the driver completed the mission",
    },
    "scalars": {"window": "int: window length in ticks", "fields": "str array", "classes": "str array"},
    "tick": "tick k holds the telemetry emitted at t_sim[k] and the command sent in reply to it",
    "replay": "manifest samples[config][split][i]['spec'] rebuilds the SimSpec: tod_lab.maneuvers.spec_from_record "
              "(soak missions were simulated as a fleet: re-simulating one alone gives another noise draw)",
}


@dataclass(frozen=True)
class Job:
    config: Config
    split: str
    index: int
    maneuver: ManeuverName | None  # None: a soak mission
    spec: SimSpec
    attempt: int = 0
    twin: int = -1
    magnitude_deg: float = float("nan")
    batch: int = -1  # soak missions: the fleet batch and its seed
    batch_seed: int = 0


@dataclass
class Done:
    job: Job
    arrays: SampleArrays
    win_start: int


def _sample_rng(seed: int, split: str, index: int, attempt: int) -> np.random.Generator:
    # independent of the configuration: sample i is the same maneuver (geometry, driver,
    # noise seeds) on ev1, ev2 and ev4, as the paper fed one ToD dataset to three vehicles
    return np.random.default_rng([seed, _SPLIT_KEY[split], index, attempt])


def class_sequence(counts: dict[str, int]) -> list[ManeuverName]:
    out: list[ManeuverName] = []
    for c in CLASSES:
        n = int(counts.get(c, 0))
        if n < 0:
            raise ValueError(f"count for {c} must be >= 0")
        out.extend([c] * n)  # type: ignore[list-item]
    unknown = set(counts) - set(CLASSES)
    if unknown:
        raise ValueError(f"unknown classes in counts: {sorted(unknown)}")
    return out


def clean_job(seed: int, config: Config, split: str, index: int, maneuver: ManeuverName, attempt: int = 0,
              plant: PlantProfile = "nominal") -> Job:
    rng = _sample_rng(seed, split, index, attempt)
    spec = maneuver_spec(rng, maneuver, config, mission_id=f"{split}-{index:04d}")
    if plant != "nominal":  # the van and the driver drawn per sample (plant seed: the noise seed)
        spec = dataclasses.replace(spec, plant=plant)
    return Job(config, split, index, maneuver, spec, attempt)


def soak_specs(configs: Sequence[Config], hours: float, plant: PlantProfile) -> list[SimSpec]:
    """The clean soak missions of ``hours`` vehicle-hours: the same mission seeds on every drivetrain."""
    if not (math.isfinite(hours) and hours >= 0.0):
        raise ValueError("soak hours must be finite and >= 0")
    if not configs or hours == 0.0:
        return []
    n = math.ceil(hours * 3600.0 / len(configs) / SOAK_MISSION_S)
    if n > len(SOAK_MISSION_SEEDS):
        raise ValueError(f"at most {len(SOAK_MISSION_SEEDS) * SOAK_MISSION_S * len(configs) / 3600:.0f} soak hours")
    seeds = SOAK_MISSION_SEEDS[:n]
    return [SimSpec(generate_mission(s, "sim-1"), config=c, driver_seed=s, noise_seed=s + SOAK_NOISE_OFFSET,
                    plant=plant) for s in seeds for c in configs]


@dataclass(frozen=True)
class SoakJob:
    batch: int
    batch_seed: int
    specs: tuple[SimSpec, ...]


def soak_jobs(seed: int, specs: Sequence[SimSpec], batch: int = SOAK_BATCH) -> list[SoakJob]:
    return [SoakJob(b, int(np.random.default_rng([seed, _SOAK_KEY, b]).integers(0, 2**31 - 1)),
                    tuple(specs[i:i + batch])) for b, i in enumerate(range(0, len(specs), batch))]


def _run_soak(job: SoakJob) -> list[Done]:
    from tod_lab.simulate import simulate_fleet

    out = []
    for k, trace in enumerate(simulate_fleet(job.specs, batch_seed=job.batch_seed)):
        spec = trace.spec
        out.append(Done(Job(spec.config, SOAK_SPLIT, job.batch * SOAK_BATCH + k, None, spec, batch=job.batch,
                            batch_seed=job.batch_seed), trace_arrays(trace), -1))
    return out


def _run(job: Job) -> Done:
    a = run_sample(job.spec)
    return Done(job, a, window_start(a.anchor, a.n))


class _Runner:
    """Runs jobs in-process (jobs=1) or on a spawn pool; results in submission order."""

    def __init__(self, jobs: int) -> None:
        self.jobs = max(1, jobs)
        self._pool: ProcessPoolExecutor | None = None

    def __enter__(self) -> _Runner:
        if self.jobs > 1:
            self._pool = ProcessPoolExecutor(self.jobs, mp_context=get_context("spawn"))
        return self

    def __exit__(self, *exc: object) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)

    def map(self, jobs: Sequence[Job], tick: Callable[[], None]) -> list[Done]:
        out: list[Done] = []
        results = map(_run, jobs) if self._pool is None else self._pool.map(_run, jobs, chunksize=4)
        for d in results:
            out.append(d)
            tick()
        return out

    def soak(self, jobs: Sequence[SoakJob], tick: Callable[[], None]) -> list[Done]:
        out: list[Done] = []
        results = map(_run_soak, jobs) if self._pool is None else self._pool.map(_run_soak, jobs)
        for batch in results:
            out += batch
            for _ in batch:
                tick()
        return out


@dataclass
class SplitData:
    """One ``<config>-<split>.npz`` in memory."""

    config: str
    split: str
    arrays: dict[str, npt.NDArray[Any]]
    records: list[dict[str, Any]] = field(default_factory=list)

    @property
    def n(self) -> int:
        return int(self.arrays["label"].shape[0])

    @property
    def labels(self) -> npt.NDArray[np.int8]:
        return self.arrays["label"]

    @property
    def window(self) -> int:
        return int(self.arrays["window"])

    def ticks(self, i: int) -> slice:
        off = self.arrays["offsets"]
        return slice(int(off[i]), int(off[i + 1]))

    def sample(self, key: str, i: int) -> npt.NDArray[Any]:
        """Per-tick array ``key`` of sample ``i``."""
        return self.arrays[key][self.ticks(i)]

    def features(self, i: int, feature_set: str) -> npt.NDArray[np.float32]:
        """All ticks of sample ``i`` as ``feature_set`` rows."""
        return select(self.sample("raw", i), feature_set)

    def windows(self, feature_set: str, shift: int = 0, length: int | None = None) -> npt.NDArray[np.float32]:
        """``(N, W, F)`` windows of every sample, moved by ``shift`` ticks (clipped to the sample)."""
        w = length or self.window
        rows = []
        for i in range(self.n):
            sl = self.ticks(i)
            n_ticks = sl.stop - sl.start
            s = int(np.clip(int(self.arrays["win_start"][i]) + shift, 0, n_ticks - w))
            rows.append(self.arrays["raw"][sl.start + s : sl.start + s + w])
        raw = np.stack(rows) if rows else np.empty((0, w, len(RAW_FIELDS)), dtype=np.float32)
        return select(raw, feature_set)


@dataclass
class Dataset:
    root: Path
    manifest: dict[str, Any]
    _cache: dict[tuple[str, str], SplitData] = field(default_factory=dict)

    @property
    def configs(self) -> list[str]:
        return list(self.manifest["configs"])

    def split(self, config: str, split: str) -> SplitData:
        key = (config, split)
        if key not in self._cache:
            path = self.root / f"{config}-{split}.npz"
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
            recs = self.manifest["samples"][config][split]
            self._cache[key] = SplitData(config, split, arrays, recs)
        return self._cache[key]

    def spec(self, config: str, split: str, i: int) -> SimSpec:
        """The exact SimSpec of a sample, to re-simulate it."""
        return spec_from_record(self.manifest["samples"][config][split][i]["spec"])


class DatasetError(ValueError):
    """A dataset directory that cannot be used: missing, unreadable, or of another format version."""


def load(directory: str | Path) -> Dataset:
    root = Path(directory)
    path = root / "manifest.json"
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise DatasetError(f"{path}: no dataset here (make one with `tod dataset --out {root}`)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DatasetError(f"{path}: unreadable manifest: {exc}") from None
    schema = manifest.get("schema") if isinstance(manifest, dict) else None
    if schema != SCHEMA:
        raise DatasetError(f"{path}: dataset format {schema!r}, this code reads {SCHEMA!r}; regenerate it with "
                           f"`tod dataset --out {root}` (or point --data at another directory)")
    return Dataset(root, manifest)


def manifest_sha256(directory: str | Path) -> str:
    return hashlib.sha256((Path(directory) / "manifest.json").read_bytes()).hexdigest()


def code_version() -> str:
    """``git describe --always --dirty`` of the work tree, or ``unknown``."""
    try:
        out = subprocess.run(["git", "describe", "--always", "--dirty", "--abbrev=12"], capture_output=True,
                             text=True, timeout=10, cwd=Path(__file__).resolve().parent, check=False)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return out.stdout.strip() or "unknown"


def created_stamp() -> str:
    """ISO UTC time, from ``SOURCE_DATE_EPOCH`` when set (reproducible builds)."""
    epoch = os.environ.get("SOURCE_DATE_EPOCH")
    t = float(epoch) if epoch else time.time()
    return datetime.fromtimestamp(t, UTC).isoformat(timespec="seconds")


def _pack(done: list[Done], window: int) -> dict[str, npt.NDArray[Any]]:
    arrs = [d.arrays for d in done]
    offsets = np.zeros(len(done) + 1, dtype=np.int64)
    offsets[1:] = np.cumsum([a.n for a in arrs])

    def cat(name: str, dtype: Any, width: int | None) -> npt.NDArray[Any]:
        if not arrs:
            return np.empty((0,) if width is None else (0, width), dtype=dtype)
        return np.concatenate([getattr(a, name) for a in arrs]).astype(dtype)

    attack_start = []
    for a in arrs:
        idx = np.flatnonzero(a.attacked)
        attack_start.append(int(idx[0]) if idx.size else -1)
    return {
        "fields": np.array(RAW_FIELDS),
        "classes": np.array(CLASSES),
        "window": np.array(window, dtype=np.int32),
        "raw": cat("raw", np.float32, len(RAW_FIELDS)),
        "xy": cat("xy", np.float32, 2),
        "t_sim": cat("t_sim", np.float64, None),
        "sent": cat("sent", np.float32, 3),
        "delivered": cat("delivered", np.float32, 3),
        "attacked": cat("attacked", np.bool_, None),
        "offsets": offsets,
        "label": np.array([-1 if d.job.maneuver is None else CLASSES.index(d.job.maneuver) for d in done],
                          dtype=np.int8),
        "win_start": np.array([d.win_start for d in done], dtype=np.int32),
        "anchor": np.array([a.anchor for a in arrs], dtype=np.int32),
        "attack_start": np.array(attack_start, dtype=np.int32),
        "magnitude_deg": np.array([d.job.magnitude_deg for d in done], dtype=np.float32),
        "twin": np.array([d.job.twin for d in done], dtype=np.int32),
        "completed": np.array([a.completed for a in arrs], dtype=np.bool_),
    }


def _record(d: Done) -> dict[str, Any]:
    a = d.arrays
    atk = np.flatnonzero(a.attacked)
    rec: dict[str, Any] = {
        "index": d.job.index,
        "maneuver": d.job.maneuver,
        "attempt": d.job.attempt,
        "ticks": a.n,
        "completed": a.completed,
        "anchor": a.anchor,
        "win_start": d.win_start,
        "gate_t": None if np.isnan(a.gate_t) else round(a.gate_t, 3),
        "spec": spec_record(d.job.spec),
    }
    if d.job.batch >= 0:
        rec.update(mission_seed=d.job.spec.driver_seed, batch=d.job.batch, batch_seed=d.job.batch_seed,
                   sim_s=round(float(a.t_sim[-1]), 1) if a.n else 0.0)
    if d.job.twin >= 0:
        in_win = 0
        if d.win_start >= 0:
            in_win = int(np.count_nonzero((atk >= d.win_start) & (atk < d.win_start + WINDOW)))
        rec.update(twin=d.job.twin, magnitude_deg=d.job.magnitude_deg, attacked_ticks=int(atk.size),
                   attacked_ticks_in_window=in_win,
                   attack_t_start=None if not atk.size else round(float(a.t_sim[atk[0]]), 3))
    return rec


def _write_npz(path: Path, arrays: dict[str, npt.NDArray[Any]]) -> str:
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, **arrays)  # type: ignore[arg-type]
    tmp.replace(path)
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _attack_jobs(seed: int, config: Config, test: list[Done], n_attacks: int, magnitude_range: tuple[float, float],
                 sign: str) -> list[Job]:
    jobs: list[Job] = []
    usable = [i for i, d in enumerate(test) if d.win_start >= 0 and d.arrays.gate >= 0]
    if n_attacks > len(usable):
        raise ValueError(f"{n_attacks} attacks per set but only {len(usable)} usable test samples for {config}")
    for point in (1, 2):
        rng = np.random.default_rng([seed, _ATTACK_KEY, _CONFIG_KEY[config], point])
        chosen = sorted(int(i) for i in rng.choice(usable, size=n_attacks, replace=False))
        for j, ti in enumerate(chosen):
            twin = test[ti]
            mag = float(rng.uniform(*magnitude_range))
            if sign == "oppose":
                s = -turn_sign(twin.job.maneuver)
            elif sign == "random":
                s = 1.0 if rng.random() < 0.5 else -1.0
            else:
                raise ValueError("sign must be 'oppose' or 'random'")
            eps = round(s * mag, 2)
            for stealth in (False, True):
                split = f"fdi{point}" + ("-stealth" if stealth else "")
                atk = fdi_spec(twin.job.maneuver, point, eps, twin.arrays.gate_t, stealth=stealth,
                               attack_id=f"fdi{point}-{j:02d}", duration_s=ATTACK_DURATION_S)
                spec = dataclasses.replace(twin.job.spec, attacks=(atk,))  # the twin's van, driver and seeds
                jobs.append(Job(config, split, j, twin.job.maneuver, spec, twin=ti, magnitude_deg=eps))
    return jobs


def generate(
    out_dir: str | Path,
    seed: int = 0,
    counts: dict[str, int] | None = None,
    configs: Iterable[Config] = CONFIGS,
    *,
    test_counts: dict[str, int] | None = None,
    attacks_per_set: int = ATTACKS_PER_SET,
    magnitude_range: tuple[float, float] = MAGNITUDE_RANGE_DEG,
    sign: str = "oppose",
    plant: PlantProfile = "nominal",
    soak_hours: float = 0.0,
    jobs: int = 1,
    progress: bool = False,
) -> dict[str, Any]:
    """Simulate the dataset into ``out_dir`` (``<config>-<split>.npz`` + ``manifest.json``); returns the manifest."""
    check_profile(plant)
    counts = dict(DEFAULT_COUNTS if counts is None else counts)
    test_counts = dict(DEFAULT_TEST_COUNTS if test_counts is None else test_counts)
    cfgs = list(configs)
    for c in cfgs:
        if c not in _CONFIG_KEY:
            raise ValueError(f"unknown configuration {c!r}")
    lo, hi = magnitude_range
    if not 0.0 <= lo <= hi:
        raise ValueError("magnitude range must satisfy 0 <= lo <= hi")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    train_cls, test_cls = class_sequence(counts), class_sequence(test_counts)
    n_clean = len(train_cls) + len(test_cls)
    soak = soak_specs(cfgs, soak_hours, plant)
    n_total = len(cfgs) * (n_clean + 2 * 2 * attacks_per_set) + len(soak)
    t0 = time.perf_counter()
    results: dict[tuple[str, str], list[Done]] = {}
    with _progress(progress, n_total) as tick, _Runner(jobs) as runner:
        clean = [clean_job(seed, c, s, i, m, plant=plant) for c in cfgs
                 for s, cls in (("train", train_cls), ("test", test_cls)) for i, m in enumerate(cls)]
        done = runner.map(clean, tick)
        # a sample whose window does not fit (no turn start found, too short) is re-drawn
        for _attempt in range(1, MAX_ATTEMPTS):
            bad = [k for k, d in enumerate(done) if d.win_start < 0 or not d.arrays.completed]
            if not bad:
                break
            redo = [clean_job(seed, done[k].job.config, done[k].job.split, done[k].job.index,
                              done[k].job.maneuver or "lt", done[k].job.attempt + 1, plant) for k in bad]
            for k, d in zip(bad, runner.map(redo, lambda: None), strict=True):
                done[k] = d
        for d in done:
            if d.win_start < 0:
                raise RuntimeError(f"no usable window for {d.job.config}/{d.job.split}/{d.job.index} "
                                   f"after {MAX_ATTEMPTS} attempts")
            results.setdefault((d.job.config, d.job.split), []).append(d)
        atk_jobs = [j for c in cfgs for j in _attack_jobs(seed, c, results.get((c, "test"), []), attacks_per_set,
                                                          magnitude_range, sign)]
        for d in runner.map(atk_jobs, tick):
            test = results[(d.job.config, "test")]
            results.setdefault((d.job.config, d.job.split), []).append(
                Done(d.job, d.arrays, test[d.job.twin].win_start))
        for d in runner.soak(soak_jobs(seed, soak), tick):
            rows = results.setdefault((d.job.config, SOAK_SPLIT), [])
            rows.append(Done(dataclasses.replace(d.job, index=len(rows)), d.arrays, -1))
    elapsed = time.perf_counter() - t0
    files: dict[str, str] = {}
    samples: dict[str, dict[str, list[dict[str, Any]]]] = {}
    sim_s = 0.0
    for c in cfgs:
        samples[c] = {}
        for s in SPLITS:
            ds = results.get((c, s), [])
            files[f"{c}-{s}.npz"] = _write_npz(out / f"{c}-{s}.npz", _pack(ds, WINDOW))
            samples[c][s] = [_record(d) for d in ds]
            sim_s += sum(float(d.arrays.t_sim[-1]) for d in ds if d.arrays.n)
    manifest: dict[str, Any] = {
        "schema": SCHEMA,
        "created": created_stamp(),
        "code_version": code_version(),
        "seed": seed,
        "plant": plant,
        "driver_profile": "fixed" if plant == "nominal" else "drawn",
        "configs": cfgs,
        "classes": list(CLASSES),
        "counts": {"train": {c: counts.get(c, 0) for c in CLASSES},
                   "test": {c: test_counts.get(c, 0) for c in CLASSES}},
        "sample_rate_hz": 10.0,
        "window": {"length": WINDOW, "pre_s": PRE_S, "post_s": POST_S, "pre": PRE,
                   "anchor": "injection point 1: first sent command at which the MITM's turn_start trigger fires "
                             "(|alpha| >= 60 deg after < 20 deg), searched once the vehicle is within 40 m of the "
                             "turn node; attacked samples use their clean twin's window"},
        "attacks": {
            "per_set": attacks_per_set, "profile": "pulse", "duration_s": ATTACK_DURATION_S,
            "points": {"1": "trigger turn_start", "2": "trigger mid_turn"},
            "magnitude_range_deg": [lo, hi],
            "sign": ("opposes the turn: negative for lt and ut (left U-turns), positive for rt" if sign == "oppose"
                     else "random"),
            "stealth": {"fdi1/fdi2": False, "fdi1-stealth/fdi2-stealth": True},
            "selection": "per config and point, attacks_per_set test samples drawn without replacement; "
                         "stealth on and off share maneuvers and magnitudes",
        },
        "soak": {
            "hours_requested": soak_hours,
            "hours": round(sum(float(d.arrays.t_sim[-1]) for (_, s), ds in results.items() if s == SOAK_SPLIT
                               for d in ds if d.arrays.n) / 3600.0, 3),
            "missions": len(soak), "batch": SOAK_BATCH,
            "seeds": f"mission seed s in {SOAK_MISSION_SEEDS.start}.. (the same on every drivetrain), driver seed s, "
                     f"noise and plant seed s + {SOAK_NOISE_OFFSET}; fleets of {SOAK_BATCH} share a city and a noise "
                     "stream (batch_seed)",
        },
        "feature_sets": "tod_detector.features.FEATURE_SETS (select columns of raw with tod_detector.features.select)",
        "fields": list(RAW_FIELDS),
        "format": FORMAT,
        "files": files,
        "timing": {"wall_s": round(elapsed, 1), "simulated_s": round(sim_s, 1), "jobs": jobs},
        "samples": samples,
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n", encoding="utf-8")
    return manifest


class _progress:
    """A rich progress bar (or nothing); yields a tick callback."""

    def __init__(self, enabled: bool, total: int) -> None:
        self.enabled = enabled
        self.total = total
        self._bar: Any = None

    def __enter__(self) -> Callable[[], None]:
        if not self.enabled:
            return lambda: None
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn, TimeRemainingColumn

        self._bar = Progress("[progress.description]{task.description}", BarColumn(), MofNCompleteColumn(),
                             TimeElapsedColumn(), TimeRemainingColumn())
        self._bar.start()
        task = self._bar.add_task("simulating maneuvers", total=self.total)
        return lambda: self._bar.advance(task)

    def __exit__(self, *exc: object) -> None:
        if self._bar is not None:
            self._bar.stop()
