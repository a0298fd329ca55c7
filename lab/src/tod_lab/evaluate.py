"""``tod eval``: the paper's tables reproduced with the detector's own core, and beaten.

Every sample of the maneuver dataset (its clean held-out split and its FDI
splits, see :mod:`tod_lab.dataset`) is re-simulated from its recorded seeds
(physics, driver and the MITM's real relay), and the resulting message stream —
the operator's commands as sent, the telemetry as delivered — is replayed
through :class:`tod_detector.core.DetectorCore` exactly as the live service
feeds it: the CA stage, the integrity checks, the physics residual detector and
the paper's LSTM rule on onnxruntime (:class:`TurnSignatureStage`). The
dataset's clean soak (``--soak-hours``, default 20 vehicle-hours of full delivery
missions across drivetrains, plant draws and driver profiles) adds false-alarm
exposure. ``--plant`` (default ``spread``) names the plant profile the dataset must
have been simulated with; ``--protocol paper`` scores the FDI sets under the paper's
own protocol instead: the attack injected into the clean twin's *recorded* driver
inputs, open loop (no driver reaction), Table 5 beside the paper's.

Detectors reported (each is a family of the core's alerts; "combined" is any of them):

- ``paper_rule``: ``physics.turn_signature`` — the paper's ``log P(expected) < log P(other)``
  (the turn-signature stage is the paper's rule, so it is one detector);
- ``residual``: ``physics.residual`` — our single-track residual with CUSUM;
- ``integrity``: ``integrity.*`` (command mismatch, stream gaps) — blind to stealth by construction;
- ``route``: ``route.*`` — the CA stage's wrong-maneuver, off-route and time-window checks;
- ``combined``: any firing alert of the detector.

Scoring is :mod:`tod_lab.scoring`, one rule for every path: an attacked run is
detected only by an alert that *starts* between its first attacked command and
``--detect-within`` (5 s) after its last one; every other alert start is a
false alarm (clean runs anywhere, attacked runs outside that window). Test sets
follow the paper: ``A.p`` is the ToD-input model on its drivetrain with the
attack visible (stealth off), ``B.p``/``C.p``/``D.p`` are ev1/ev2/ev4 with the
physics models and stealth ON (echo and steering feedback rewritten); the same
B-D sets with stealth off are reported too; ``p`` is the injection point (1 =
start of the turn, 2 = mid-turn). ``--attacks FILE`` evaluates any list of
AttackSpec instead, on maneuvers drawn stratified across ``--maneuvers``.

``--auth`` (default ``insider``) is the wire's message authentication
(:data:`tod_lab.simulate.AUTH_MODES`, see :mod:`tod_lab.simulate`): ``insider`` is what the demo and
compose run (keys everywhere, the MITM holds the symmetric keys and re-signs what it modifies), so
every message verifies and the paper's attacks reach the physics and context-aware stages, exactly as
the figures published before authentication existed; ``outsider`` is the keyless MITM (its rewrites
fail verification: the vehicle refuses its commands, the detector its telemetry); ``off`` feeds the
detector unauthenticated messages (the evaluation before issue 8). Stored attacked runs are
re-simulated under ``outsider`` (they were recorded with every command executed).
``--adaptive`` runs the adaptive attacker's benchmark (:mod:`tod_lab.eval_attacks`): the shipped
spec set (or ``--attacks``) under ``insider`` and ``outsider``, the clean runs also under ``off``,
and issue 8's targets.

The work is split by noun: :mod:`tod_lab.eval_jobs` (what runs), :mod:`tod_lab.eval_replay`
(the detector on each run), :mod:`tod_lab.eval_metrics` (the figures and targets),
:mod:`tod_lab.eval_report` (tables, markdown, plots); this module is the command line.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from tod_detector.turn_model import CLASSES
from tod_lab import scoring
from tod_lab.cli import hours_arg
from tod_lab.dataset import DEFAULT_PLANT, DEFAULT_SOAK_HOURS, Dataset, DatasetError, generate, load
from tod_lab.eval_jobs import (
    DEFAULT_A_CONFIG,
    DEFAULT_PER_ATTACK,
    PROTOCOLS,
    SpecFileError,
    custom_jobs,
    default_jobs,
    load_specs,
)
from tod_lab.eval_metrics import aggregate, aggregate_custom, targets
from tod_lab.eval_replay import run
from tod_lab.scoring import Rule
from tod_lab.simulate import AUTH_MODES, DEFAULT_AUTH
from tod_mitm_proxy.attacks import AttackSpec
from tod_vehicle_sim.plant import PLANTS

EXIT_USAGE = 2


def _maneuvers(text: str) -> tuple[str, ...]:
    out = tuple(m.strip() for m in text.split(",") if m.strip())
    if not out or len(set(out)) != len(out) or set(out) - set(CLASSES):
        raise argparse.ArgumentTypeError(f"expected distinct maneuvers among {','.join(CLASSES)} (got {text!r})")
    return out


def _seconds(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds, got {text!r}") from None
    if not (math.isfinite(v) and v >= 0.0):
        raise argparse.ArgumentTypeError("must be finite and >= 0")
    return v


def _positive(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError("must be >= 1")
    return v


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="tod eval", description=__doc__.split("\n\n")[0] if __doc__ else None)
    p.add_argument("--data", type=Path, default=Path("data"), help="dataset directory (tod dataset --out ...)")
    p.add_argument("--json", type=Path, help="write every figure as JSON here")
    p.add_argument("--report", type=Path, help="write report.md and PNG plots into this directory")
    p.add_argument("--attacks", type=Path, help="JSON list of AttackSpec (the MITM's schema) to evaluate instead")
    p.add_argument("--per-attack", type=_positive, default=DEFAULT_PER_ATTACK,
                   help="held-out maneuvers per custom attack and configuration, stratified over --maneuvers")
    p.add_argument("--maneuvers", type=_maneuvers, default=CLASSES,
                   help="maneuvers the custom attacks are drawn from, e.g. lt,rt (default lt,rt,ut)")
    p.add_argument("--detect-within", type=_seconds, default=scoring.DEFAULT_DETECT_WITHIN_S, metavar="S",
                   help="an alert detects an attack only when it starts between the first attacked command and "
                        "S seconds after the last one (default 5)")
    p.add_argument("--jobs", type=_positive, default=2, help="worker processes")
    p.add_argument("--soak-hours", type=hours_arg, default=DEFAULT_SOAK_HOURS, metavar="H",
                   help="clean full missions (false-alarm exposure), vehicle-hours over all drivetrains, taken from "
                        "the dataset's soak (default 20; 0: none)")
    p.add_argument("--plant", choices=PLANTS, default=DEFAULT_PLANT,
                   help="plant profile the dataset is simulated with (default spread; generated when --data is empty)")
    p.add_argument("--protocol", choices=PROTOCOLS, default="closed-loop",
                   help="closed-loop: the runs as simulated, our operator reacts (default); paper: the FDI added to "
                        "the clean twin's recorded inputs, open loop, as the paper built its test sets")
    p.add_argument("--a-config", default=DEFAULT_A_CONFIG, choices=("ev1", "ev2", "ev4"),
                   help="drivetrain of test sets A (the ToD-input model)")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of the dataset (when --data has to be generated) and of the custom-attack maneuver draw")
    p.add_argument("--auth", choices=AUTH_MODES, default=None,
                   help=f"message authentication on the wire: insider (the MITM holds the keys; default), outsider "
                        f"(it holds none), off (nothing verified). With --adaptive: default both insider and "
                        f"outsider (default without: {DEFAULT_AUTH})")
    p.add_argument("--adaptive", action="store_true",
                   help="the adaptive attacker's benchmark (issue 8): the shipped adaptive profiles (or --attacks) "
                        "under insider and outsider, clean runs also under off, the targets")
    p.add_argument("--calibration", type=Path, default=None, metavar="FILE",
                   help="the residual detector's calibration (default: the detector's shipped models/residual.json)")
    p.add_argument("--resimulate", action="store_true",
                   help="re-simulate every stored maneuver from its seeds instead of replaying its stored messages")
    return p


def _dataset(ns: argparse.Namespace) -> Dataset:
    """The dataset of ``--data``, generated first when there is none; DatasetError when it does not fit."""
    if not (ns.data / "manifest.json").exists():
        # the evaluation needs only the held-out, FDI and soak splits; their samples do not depend on the
        # training split, so these are exactly the samples `tod dataset --seed N --plant P` would write
        print(f"no dataset at {ns.data}: simulating the evaluation splits (held-out, FDI, {ns.soak_hours:g} soak "
              f"vehicle-hours; plant {ns.plant}, seed {ns.seed}) first")
        generate(ns.data, seed=ns.seed, counts={c: 0 for c in CLASSES}, plant=ns.plant, soak_hours=ns.soak_hours,
                 jobs=ns.jobs, progress=True)
    ds = load(ns.data)
    plant = ds.manifest.get("plant")
    if plant != ns.plant:
        raise DatasetError(f"{ns.data} was simulated with plant {plant!r}, --plant asks {ns.plant!r}: pass "
                           f"--plant {plant} or another --data directory (generated when empty)")
    return ds


def eval_main(argv: Sequence[str] | None = None) -> int:
    from tod_lab import eval_report

    ns = parser().parse_args(argv)
    rule = Rule(ns.detect_within)
    specs: list[AttackSpec] | None = None
    if ns.adaptive and ns.protocol == "paper":
        print("tod eval: error: --adaptive scores attack specs; --protocol paper does not apply", file=sys.stderr)
        return EXIT_USAGE
    if ns.protocol == "paper" and ns.auth == "outsider":
        print("tod eval: error: --protocol paper replays recorded inputs whose attacks every vehicle executed; "
              "an outsider's commands would be refused (use --auth insider or off)", file=sys.stderr)
        return EXIT_USAGE
    if ns.attacks is not None or ns.adaptive:
        if ns.protocol == "paper":
            print("tod eval: error: --protocol paper scores the paper's FDI sets; it does not apply to --attacks",
                  file=sys.stderr)
            return EXIT_USAGE
        from tod_lab.eval_attacks import ADAPTIVE_FILE

        try:
            specs = load_specs(ns.attacks if ns.attacks is not None else ADAPTIVE_FILE)
        except SpecFileError as exc:
            print(f"tod eval: error: {exc}", file=sys.stderr)
            return EXIT_USAGE
    t0 = time.perf_counter()
    if ns.adaptive:
        assert specs is not None
        return _adaptive(ns, specs, rule, t0)
    auth = ns.auth or DEFAULT_AUTH
    try:
        ds = _dataset(ns)
        jobs = (custom_jobs(ds, specs, ns.per_attack, ns.maneuvers, ns.seed, ns.soak_hours) if specs is not None
                else default_jobs(ds, ns.a_config, ns.soak_hours, ns.protocol))
    except ValueError as exc:  # DatasetError, SoakShortError, a selection the dataset cannot serve
        print(f"tod eval: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    results = run(jobs, ns.jobs, data=ns.data, resimulate=ns.resimulate, auth=auth, calibration=ns.calibration)
    if specs is not None:
        rep = aggregate_custom(results, specs, rule)
        rep["selection"] = {"per_attack": ns.per_attack, "maneuvers": list(ns.maneuvers), "seed": ns.seed}
    else:
        rep = aggregate(results, ns.a_config, rule)
        rep["targets"] = targets(rep, ns.plant, ns.protocol)
    rep["setup"] = {"plant": ns.plant, "protocol": ns.protocol, "soak_hours": ns.soak_hours, "auth": auth,
                    "calibration": str(ns.calibration or "shipped"),
                    "dataset": {k: ds.manifest.get(k) for k in ("schema", "seed", "plant", "code_version")}}
    if specs is not None:
        eval_report.print_custom(rep)
    else:
        eval_report.print_tables(rep)
    rep["wall_s"] = round(time.perf_counter() - t0, 1)
    if ns.json is not None:
        ns.json.parent.mkdir(parents=True, exist_ok=True)
        ns.json.write_text(json.dumps(rep, indent=2, default=str), encoding="utf-8")
    if ns.report is not None:
        if specs is not None:
            eval_report.write_custom_report(rep, ns.report, results)
        else:
            eval_report.write_report(rep, ns.report, results)
        print(f"report: {ns.report / 'report.md'}")
    print(f"eval took {rep['wall_s']:.0f} s")
    return 0


def _adaptive(ns: argparse.Namespace, specs: list[AttackSpec], rule: Rule, t0: float) -> int:
    from tod_lab import eval_attacks

    modes = eval_attacks.MODES if ns.auth is None else (ns.auth,)
    try:
        ds = _dataset(ns)
        rep = eval_attacks.run_adaptive(ds, specs, per_attack=ns.per_attack, maneuvers=ns.maneuvers, seed=ns.seed,
                                        soak_hours=ns.soak_hours, workers=ns.jobs, data=ns.data, rule=rule,
                                        modes=modes, calibration=ns.calibration)
    except ValueError as exc:
        print(f"tod eval: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    rep["setup"] = {"plant": ns.plant, "soak_hours": ns.soak_hours, "attacks": str(ns.attacks or "adaptive.json"),
                    "calibration": str(ns.calibration or "shipped"),
                    "dataset": {k: ds.manifest.get(k) for k in ("schema", "seed", "plant", "code_version")}}
    eval_attacks.print_report(rep)
    rep["wall_s"] = round(time.perf_counter() - t0, 1)
    if ns.json is not None:
        ns.json.parent.mkdir(parents=True, exist_ok=True)
        ns.json.write_text(json.dumps(rep, indent=2, default=str), encoding="utf-8")
    if ns.report is not None:
        ns.report.mkdir(parents=True, exist_ok=True)
        (ns.report / "report.md").write_text("# Adaptive attacker\n\n" + eval_attacks.markdown(rep) + "\n",
                                             encoding="utf-8")
        print(f"report: {ns.report / 'report.md'}")
    print(f"eval took {rep['wall_s']:.0f} s")
    return 0
