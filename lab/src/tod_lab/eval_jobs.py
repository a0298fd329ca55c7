"""The runs ``tod eval`` scores, as jobs: the paper's test sets, custom attacks, and the clean soak.

A :class:`Job` names one stored run of a dataset (:mod:`tod_lab.dataset`) and how it is
played: replayed as recorded (``closed-loop``, the default: the operator reacted to what the
vehicle did), or, for the paper's protocol, the attacked sample re-driven open loop by its clean
twin's recorded inputs (:mod:`tod_lab.paper_protocol`). Custom attacks carry their own SimSpec
record and are simulated. The soak is the dataset's ``soak`` split: clean full missions across
drivetrains, plant draws and driver profiles, up to ``--soak-hours``.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, get_args

import numpy as np
from pydantic import ValidationError

from tod_detector.features import CONFIG_FEATURE_SET
from tod_detector.turn_model import CLASSES
from tod_lab.dataset import SOAK_SPLIT, Dataset
from tod_mitm_proxy.attacks import (
    DEFAULT_DRIFT_RATE_DEG_S,
    DEFAULT_DRIFT_RATE_PCT_S,
    SPOOF_PROFILES,
    AttackSpec,
    shape_of,
)

#: ``closed-loop``: the runs as simulated (our operator reacts); ``paper``: FDI on recorded inputs, open loop.
Protocol = Literal["closed-loop", "paper"]
PROTOCOLS: tuple[Protocol, ...] = get_args(Protocol)
SET_CONFIG = {"B": "ev1", "C": "ev2", "D": "ev4"}
DEFAULT_A_CONFIG = "ev4"
DEFAULT_PER_ATTACK = 30
#: Keys the custom-attack maneuver draw (with ``--seed``).
_PICK_KEY = 12
#: The soak may fall short of the requested hours by this fraction (missions come whole).
SOAK_SLACK = 0.02


@dataclass(frozen=True)
class Job:
    kind: str  # clean | attack | soak | custom
    config: str
    split: str
    index: int
    spec: dict[str, Any] | None  # the SimSpec record (re-simulation, custom attacks)
    label: str | None  # the maneuver of a one-turn sample; None for a soak mission
    feature_sets: tuple[str, ...]
    custom: int = -1  # index into --attacks
    open_loop: bool = False  # the paper's protocol: the clean twin's recorded inputs, no driver reaction


def fs_of_set(letter: str, a_config: str) -> tuple[str, str]:
    """(drivetrain, feature set) of the paper's test set ``letter``."""
    return (a_config, "A") if letter == "A" else (SET_CONFIG[letter], letter)


class SoakShortError(ValueError):
    """The dataset holds fewer soak hours than asked for."""


def soak_jobs(ds: Dataset, hours: float) -> list[Job]:
    """The dataset's soak missions, in order, until ``hours`` vehicle-hours (taken evenly over drivetrains)."""
    if hours <= 0.0:
        return []
    recs = {c: ds.manifest["samples"][c].get(SOAK_SPLIT, []) for c in ds.configs}
    per_config = hours * 3600.0 / len(ds.configs)
    jobs: list[Job] = []
    have = 0.0
    for c, rows in recs.items():
        acc = 0.0
        for i, rec in enumerate(rows):
            if acc >= per_config:
                break
            jobs.append(Job("soak", c, SOAK_SPLIT, i, rec["spec"], None, (CONFIG_FEATURE_SET[c],)))
            acc += float(rec["sim_s"])
        have += acc
    if have < hours * 3600.0 * (1.0 - SOAK_SLACK):
        raise SoakShortError(f"{ds.root} holds {have / 3600.0:.2f} clean soak vehicle-hours, --soak-hours asks "
                             f"{hours:g}: regenerate it with `tod dataset --out {ds.root} --soak-hours {hours:g}` "
                             f"(or ask for fewer)")
    return jobs


def default_jobs(ds: Dataset, a_config: str, soak_hours: float, protocol: Protocol = "closed-loop") -> list[Job]:
    """The paper's sets: every held-out maneuver and FDI sample of every drivetrain, plus the soak."""
    jobs: list[Job] = []
    for config in ds.configs:
        sets = (CONFIG_FEATURE_SET[config],) + (("A",) if config == a_config else ())
        for split in ("test", "fdi1", "fdi2", "fdi1-stealth", "fdi2-stealth"):
            kind = "clean" if split == "test" else "attack"
            for i, rec in enumerate(ds.manifest["samples"][config][split]):
                jobs.append(Job(kind, config, split, i, rec["spec"], rec["maneuver"], sets,
                                open_loop=protocol == "paper" and kind == "attack"))
    return jobs + soak_jobs(ds, soak_hours)


def _usable(rec: dict[str, Any]) -> bool:
    return bool(rec.get("completed")) and rec.get("gate_t") is not None and int(rec.get("win_start", -1)) >= 0


def stratified_pick(records: Sequence[dict[str, Any]], n: int, maneuvers: Sequence[str], seed: int) -> list[int]:
    """``n`` held-out maneuvers (indices into ``records``) spread as evenly as possible over ``maneuvers``.

    Each maneuver gets ``n // len(maneuvers)``, the remainder goes to maneuvers in a seeded random order;
    within a maneuver the samples are drawn without replacement from the usable ones (completed, with a
    turn-start gate and a window). Deterministic in ``seed``; the same on every configuration of a
    dataset (sample ``i`` is the same maneuver on ev1, ev2 and ev4).
    """
    kinds = [m for m in CLASSES if m in maneuvers]
    if not kinds or len(set(maneuvers)) != len(maneuvers) or set(maneuvers) - set(CLASSES):
        raise ValueError(f"maneuvers must be distinct and among {','.join(CLASSES)}, got {','.join(maneuvers)}")
    if n < 1:
        raise ValueError("need at least one maneuver per attack")
    rng = np.random.default_rng([seed, _PICK_KEY])
    base, extra = divmod(n, len(kinds))
    bonus = set(int(i) for i in rng.permutation(len(kinds))[:extra])
    chosen: list[int] = []
    for j, m in enumerate(kinds):
        want = base + (1 if j in bonus else 0)
        pool = [i for i, rec in enumerate(records) if rec["maneuver"] == m and _usable(rec)]
        if want > len(pool):
            raise ValueError(f"{n} maneuvers per attack need {want} {m} held-out maneuvers, the dataset has "
                             f"{len(pool)} usable ones (lower --per-attack or generate more with --test-counts)")
        chosen += [int(i) for i in rng.choice(pool, size=want, replace=False)] if want else []
    return sorted(chosen)


def custom_jobs(ds: Dataset, specs: list[AttackSpec], per_spec: int, maneuvers: Sequence[str] = CLASSES,
                seed: int = 0, soak_hours: float = 0.0) -> list[Job]:
    """Every custom attack on the same ``per_spec`` held-out maneuvers of every configuration (stratified over
    ``maneuvers``), plus those maneuvers' clean twins (FPR) and the soak (false alarms per vehicle-hour)."""
    jobs = []
    for config in ds.configs:
        recs = ds.manifest["samples"][config]["test"]
        picks = stratified_pick(recs, per_spec, maneuvers, seed)
        for i in picks:
            jobs.append(Job("clean", config, "test", i, recs[i]["spec"], recs[i]["maneuver"],
                            (CONFIG_FEATURE_SET[config],)))
        for k, atk in enumerate(specs):
            for i in picks:
                rec = recs[i]
                trig = atk.trigger
                if trig.kind in ("turn_start", "mid_turn") and trig.t_sim is None and rec.get("gate_t") is not None:
                    trig = trig.model_copy(update={"t_sim": rec["gate_t"]})
                spec = {**rec["spec"], "attacks": [atk.model_copy(update={"trigger": trig, "id": f"custom-{k}"})
                                                   .model_dump(mode="json")]}
                jobs.append(Job("custom", config, f"custom-{k}", i, spec, rec["maneuver"],
                                (CONFIG_FEATURE_SET[config],), custom=k))
    return jobs + soak_jobs(ds, soak_hours)


def job_key(j: Job) -> tuple[str, str, str, int, int]:
    return (j.kind, j.config, j.split, j.index, j.custom)


# -- custom attack files ---------------------------------------------------------------------------------------


class SpecFileError(ValueError):
    """A bad ``--attacks`` file; the message names the entry and the field."""


def load_specs(path: Path) -> list[AttackSpec]:
    """The AttackSpec list of an ``--attacks`` file (``vehicle_id`` may be left out: the evaluation sets it)."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise SpecFileError(f"--attacks {path}: cannot read it: {exc}") from None
    try:
        raw = json.loads(text)
    except json.JSONDecodeError as exc:
        raise SpecFileError(f"--attacks {path}: not JSON: {exc.msg} at line {exc.lineno} column {exc.colno}") from None
    if not isinstance(raw, list) or not raw:
        raise SpecFileError(f"--attacks {path}: expected a non-empty JSON list of AttackSpec objects, "
                            f"got {type(raw).__name__ if raw else 'an empty value'}")
    specs = []
    problems: list[str] = []
    for i, entry in enumerate(raw):
        if not isinstance(entry, dict):
            problems.append(f"entry {i}: expected an AttackSpec object, got {type(entry).__name__}")
            continue
        try:
            specs.append(AttackSpec.model_validate({"vehicle_id": "sim-1", **entry}))
        except ValidationError as exc:
            for err in exc.errors():
                loc = ".".join(str(x) for x in err["loc"])
                where = f"field '{loc}'" if loc else "the object"
                problems.append(f"entry {i}: {where}: {err['msg']}")
    if problems:
        head = f"--attacks {path}: {len(problems)} problem(s) (entries count from 0):"
        raise SpecFileError("\n  ".join([head, *problems[:50]]) + ("\n  ..." if len(problems) > 50 else ""))
    return specs


def spec_label(spec: AttackSpec) -> str:
    """A short, distinct label of an attack: its profile (an adaptive one with its carrier and what it spoofs),
    the channel when it is a pedal, magnitude (deg or %), direction, drift rate, window and trigger, stealth.

    A steering attack of a plain profile keeps the label it always had (``pulse 200 deg oppose 2 s turn_start
    stealth``)."""
    pedal = spec.channel != "steering"
    shape = shape_of(spec.profile, spec.carrier)
    head: str = spec.profile
    if spec.profile in SPOOF_PROFILES:
        what = {"health_spoof": f"fault {spec.fault}", "config_spoof": f"config {spec.config_target}",
                "replay": "recorded telemetry",
                "context_forge": f"{spec.forge[0]} {spec.forge[1]:g} m"}[spec.profile]
        head = f"{spec.profile} ({what}) carrier {shape}"
    if pedal:
        head += f" {spec.channel}"
    if shape in ("freeze", "custom"):
        mag = ""
    elif pedal:
        mag = f" {spec.magnitude_pct:g} %"
    else:
        mag = f" {spec.magnitude_deg:g} deg"
    rate = ""
    if shape == "drift":
        rate = (f" <= {spec.max_rate_pct_s or DEFAULT_DRIFT_RATE_PCT_S:g} %/s" if pedal
                else f" <= {spec.max_rate_deg_s or DEFAULT_DRIFT_RATE_DEG_S:g} deg/s")
    direction = "" if spec.direction == "absolute" else f" {spec.direction}"
    return (f"{head}{mag}{rate}{direction} {spec.duration_s:g} s {spec.trigger.kind}"
            + (" stealth" if spec.stealth else ""))
