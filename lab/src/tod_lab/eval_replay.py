"""Each job's message stream, fed to the detector core exactly as the live service feeds it.

A stored run is rebuilt into its wire messages (:func:`trace_from_dataset`, no
re-simulation), or re-simulated from its seeds, or (the paper's protocol) re-driven open
loop; the stream goes through :class:`tod_detector.core.DetectorCore` (:func:`replay`) and
the firing alerts become a :class:`Result`: their start times per detector family and per
alert kind, the turn verdicts, the residual's peak.

Authentication (``--auth``, :data:`tod_lab.simulate.AUTH_MODES`): the stream is fed as the live
detector service feeds its core (``tod_detector.service.DetectorService.handle``): a message that
verifies reaches ``on_telemetry``/``on_command`` with ``authenticated=True`` (False with ``off``:
nothing is verified), one that fails goes to ``on_auth_failure`` instead (telemetry the outsider
rewrote: ``bad_tag``; a forged context event, which carries no authenticator: ``missing``), and an
unauthenticated context event (``off``) reaches ``on_context`` with ``publisher_role=None``. The
simulation time is the core's ``now_mono`` (so authentication episodes go quiet after
``AUTH_QUIET_S``), and the core's sweep runs every 0.5 s as in the service.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Iterable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

from tod_detector import events as wire_events
from tod_detector.core import CoreConfig, DetectorCore
from tod_detector.features import CONFIG_FEATURE_SET, RAW_FIELDS
from tod_detector.model import AlertKind, AlertStatus, NewAlert
from tod_detector.physics_stage import TurnSignatureStage, TurnVerdict
from tod_detector.residual import ResidualCalibration
from tod_detector.turn_model import TurnClassifier, shipped
from tod_lab.dataset import Dataset, load
from tod_lab.eval_jobs import Job, job_key
from tod_lab.maneuvers import spec_from_record
from tod_lab.scoring import Run, RunKind
from tod_lab.simulate import DEFAULT_AUTH, AuthMode, SimSpec, Trace, simulate
from tod_operator_sim.driver import draw_driver
from tod_operator_sim.mission import to_geojson
from tod_proto import codec, tod_pb2
from tod_vehicle_sim.telemetry import CONFIG_ENUM
from tod_vehicle_sim.telemetry import MOTOR_POSITIONS as POSITIONS

#: Each detector is a family of the core's alerts; "combined" is any of them.
FAMILIES = {
    "paper_rule": {AlertKind.PHYSICS_TURN_SIGNATURE},
    "residual": {AlertKind.PHYSICS_RESIDUAL},
    "integrity": {AlertKind.INTEGRITY_COMMAND_MISMATCH, AlertKind.INTEGRITY_STREAM_GAP,
                  AlertKind.INTEGRITY_AUTH_FAILURE, AlertKind.INTEGRITY_UNKNOWN_CONFIG,
                  AlertKind.INTEGRITY_CONFIG_CHANGE},
    "route": {AlertKind.ROUTE_WRONG_MANEUVER, AlertKind.ROUTE_OFF_ROUTE, AlertKind.ROUTE_TIME_WINDOW},
}
DETECTORS = (*FAMILIES, "combined")
#: Further views of the alerts (``Result.starts["<view>:<feature set>"]``), reported by the adaptive-attack
#: benchmark (:mod:`tod_lab.eval_attacks`) beside the families:
#: ``physics_ca``: the physics and context-aware stages alone (turn signature, residual, route checks);
#: ``auth``: ``integrity.auth_failure`` alone; ``config``: the drivetrain checks (unknown config, config change).
VIEWS: dict[str, frozenset[AlertKind]] = {
    "physics_ca": frozenset({AlertKind.PHYSICS_TURN_SIGNATURE, AlertKind.PHYSICS_RESIDUAL, *FAMILIES["route"]}),
    "auth": frozenset({AlertKind.INTEGRITY_AUTH_FAILURE}),
    "config": frozenset({AlertKind.INTEGRITY_UNKNOWN_CONFIG, AlertKind.INTEGRITY_CONFIG_CHANGE}),
}
#: The core's sweep period in the replay (the service sweeps every 0.5 s).
SWEEP_S = 0.5


@dataclass
class AuthStats:
    """What authentication did to one run (counts of messages)."""

    #: forged context events delivered; those rejected (failed verification); those rejected and alerted
    #: (the failure belongs to an announced integrity.auth_failure episode of the vehicle)
    forged_context: int = 0
    forged_rejected: int = 0
    forged_alerted: int = 0
    #: telemetry samples whose health report the relay spoofed; rejected; rejected and alerted
    health_spoofed: int = 0
    health_rejected: int = 0
    health_alerted: int = 0
    #: telemetry samples the relay rewrote; rejected by the detector's verification
    telemetry_tampered: int = 0
    telemetry_rejected: int = 0
    #: commands the relay modified (content changed); refused by the vehicle; executed by it
    commands_tampered: int = 0
    commands_refused: int = 0
    commands_executed: int = 0
    #: ticks on which the operator sent nothing (its telemetry failed verification)
    operator_silent: int = 0

    def add(self, other: AuthStats) -> None:
        for f in dataclasses.fields(self):
            setattr(self, f.name, getattr(self, f.name) + getattr(other, f.name))

    def to_json(self) -> dict[str, int]:
        return dataclasses.asdict(self)


@dataclass
class Result:
    job: Job
    #: first and last command the MITM modified (its ground truth); None when nothing was attacked
    attack_start: float | None
    sim_s: float
    attack_end: float | None = None
    #: per feature set: (predicted class, margin = max other log P - log P(expected)) of the turn verdict
    verdicts: dict[str, tuple[str, float]] = field(default_factory=dict)
    #: per "<detector>:<feature set>": start times of its distinct firing alerts (first firing decision
    #: time per fingerprint, simulation clock), sorted
    starts: dict[str, list[float]] = field(default_factory=dict)
    #: per alert kind (the drivetrain's feature set): start times, as ``starts``
    kind_starts: dict[str, list[float]] = field(default_factory=dict)
    residual_peak: float = 0.0
    plant: str = "nominal"
    driver: str = "fixed"
    #: the wire's authentication (tod_lab.simulate.AUTH_MODES) and what it did to this run
    auth: str = DEFAULT_AUTH
    auth_stats: AuthStats = field(default_factory=AuthStats)

    @property
    def kind(self) -> RunKind:
        if self.job.kind == "clean":
            return "clean_maneuver"
        if self.job.kind == "soak":
            return "clean_mission"
        return "attacked"

    def tags(self) -> tuple[tuple[str, str], ...]:
        return (("config", self.job.config), ("maneuver", self.job.label or "mission"), ("split", self.job.split),
                ("plant", self.plant), ("driver", self.driver))

    def run(self, key: str) -> Run:
        """This run as the detector ``key`` (``"<detector>:<feature set>"``) saw it, for :mod:`tod_lab.scoring`."""
        window = None if self.attack_start is None or self.attack_end is None else (self.attack_start,
                                                                                      self.attack_end)
        return Run(self.kind, tuple(self.starts.get(key, ())), self.sim_s, window, self.tags())


# -- the worker's state (one per process) ----------------------------------------------------------------------

_CLASSIFIERS: dict[str, TurnClassifier] = {}
_CALIBRATION: ResidualCalibration | None = None
_DATASET: Dataset | None = None
_RESIMULATE = False
_AUTH: AuthMode = DEFAULT_AUTH


def init_worker(data: Path | None = None, resimulate: bool = False, auth: AuthMode = DEFAULT_AUTH,
                calibration: Path | None = None) -> None:
    """``calibration``: the residual calibration file (default: the detector's shipped one)."""
    global _CALIBRATION, _DATASET, _RESIMULATE, _AUTH
    for fs in ("A", "B", "C", "D"):
        _CLASSIFIERS[fs] = shipped(fs)
    _CALIBRATION = ResidualCalibration.load() if calibration is None else ResidualCalibration.load(calibration)
    _DATASET = load(data) if data is not None else None
    _RESIMULATE = resimulate
    _AUTH = auth


# -- stored runs back into messages ----------------------------------------------------------------------------

_MOTORS = {"ev1": 1, "ev2": 2, "ev4": 4}
_RAW = {name: i for i, name in enumerate(RAW_FIELDS)}
_SCALARS = ("steering_wheel_deg", "accelerator_pct", "brake_pct", "battery_soc", "battery_voltage_v",
            "battery_current_a", "velocity_mps", "ax_mps2", "ay_mps2", "az_mps2", "yaw_rate_radps", "roll_rad",
            "pitch_rad", "heading_rad")


def _command(vid: str, seq: int, t: float, wall_ns: int, row: Any) -> tod_pb2.ControlCommand:
    return tod_pb2.ControlCommand(header=codec.header(vid, seq, t, wall_ns), steering_wheel_deg=float(row[0]),
                                  accelerator_pct=float(row[1]), brake_pct=float(row[2]))


def trace_from_dataset(ds: Dataset, config: str, split: str, i: int) -> Trace:
    """The wire messages of a stored sample, rebuilt from its per-tick arrays (no re-simulation).

    Telemetry ``k`` carries the stored fields, the GPS fix of the stored position, and the
    echo of command ``k - 1``; command ``k`` is the operator's as sent, in reply to it —
    exactly what :func:`tod_lab.simulate.simulate` put on the wire (to float32 precision).
    """
    sd = ds.split(config, split)
    spec = ds.spec(config, split, i)
    vid, o = spec.vehicle_id, spec.mission.origin
    raw, xy, t_sim = sd.sample("raw", i), sd.sample("xy", i), sd.sample("t_sim", i)
    sent, delivered, attacked = sd.sample("sent", i), sd.sample("delivered", i), sd.sample("attacked", i)
    positions = [POSITIONS[config][k] for k in range(_MOTORS[config])]
    trace = Trace(spec)
    for k in range(len(t_sim)):
        t = float(t_sim[k])
        wall_ns = round(t * 1e9)
        row = raw[k]
        lon, lat = o.to_lonlat(float(xy[k, 0]), float(xy[k, 1]))
        msg = tod_pb2.Telemetry(header=codec.header(vid, k, t, wall_ns), config=CONFIG_ENUM[config],
                                latitude_deg=lat, longitude_deg=lon, health=tod_pb2.HEALTH_STATUS_OK,
                                wheel_speed_radps=[float(row[_RAW[f"wheel{w}_radps"]]) for w in range(4)],
                                commands_received=k)
        for name in _SCALARS:
            setattr(msg, name, float(row[_RAW[name]]))
        for m, pos in enumerate(positions):
            msg.motors.add(position=pos, speed_rpm=float(row[_RAW[f"m{m}_speed_rpm"]]),
                           torque_nm=float(row[_RAW[f"m{m}_torque_nm"]]), power_w=float(row[_RAW[f"m{m}_power_w"]]))
        if k > 0:
            msg.echo.CopyFrom(tod_pb2.CommandEcho(
                seq=k - 1, steering_wheel_deg=float(row[_RAW["echo_steering_wheel_deg"]]),
                accelerator_pct=float(row[_RAW["echo_accelerator_pct"]]), brake_pct=float(row[_RAW["echo_brake_pct"]])))
        trace.telemetry.append(msg)
        trace.sent.append(_command(vid, k, t, wall_ns, sent[k]))
        trace.delivered.append(_command(vid, k, t, wall_ns, delivered[k]))
        trace.attacked.append(bool(attacked[k]))
    return trace


# -- the detector on a stream ----------------------------------------------------------------------------------


def _mission_msg(spec: SimSpec) -> tod_pb2.Mission:
    return tod_pb2.Mission(header=codec.header(spec.vehicle_id, 0, 0.0, 0), mission_id=spec.mission.mission_id,
                           geojson=json.dumps(to_geojson(spec.mission)))


def replay(trace: Trace, feature_set: str, calibration: ResidualCalibration, classifier: TurnClassifier
           ) -> tuple[list[tuple[float, NewAlert]], list[TurnVerdict], DetectorCore]:
    """Feed a simulated run to the detector core as the live service does (authentication included, see
    the module docstring; the mode is ``trace.spec.auth``).

    Returns the (decision time, alert) pairs, every turn verdict, and the core.
    """
    events, verdicts, core, _ = replay_auth(trace, feature_set, calibration, classifier)
    return events, verdicts, core


def _alerted(core: DetectorCore, vid: str) -> bool:
    """Whether the vehicle's open auth-failure episode has raised its alert."""
    tr = core.tracks.get(vid)
    return tr is not None and tr.auth.open is not None and tr.auth.open.announced


def replay_auth(trace: Trace, feature_set: str, calibration: ResidualCalibration, classifier: TurnClassifier
                ) -> tuple[list[tuple[float, NewAlert]], list[TurnVerdict], DetectorCore, AuthStats]:
    """:func:`replay`, plus what authentication did to the run (:class:`AuthStats`)."""
    spec = trace.spec
    vid = spec.vehicle_id
    mode: AuthMode = spec.auth
    keyed = mode != "off"  # the detector holds keys and requires authentication
    stage = TurnSignatureStage({feature_set: classifier}, {spec.config: feature_set})
    core = DetectorCore(CoreConfig(max_vehicles=4, idle_ttl_s=math.inf, stale_after_s=math.inf),
                        turn_stage=stage, residual=calibration)
    core.on_mission(vid, _mission_msg(spec).geojson, 0.0)
    events: list[tuple[float, NewAlert]] = []
    verdicts: list[TurnVerdict] = []
    st = AuthStats()
    context: dict[int, list[tod_pb2.ContextEvent]] = {}
    for k, ev in trace.context:
        context.setdefault(k, []).append(ev)
    next_sweep = SWEEP_S
    for k, (tlm, sent) in enumerate(zip(trace.telemetry, trace.sent, strict=True)):
        t = tlm.header.t_sim
        tampered = trace.flag("tlm_tampered", k)
        health = trace.flag("health_spoofed", k)
        st.telemetry_tampered += tampered
        st.health_spoofed += health
        if mode == "outsider" and tampered:  # the tag no longer verifies
            events += [(t, a) for a in core.on_auth_failure(vid, "telemetry", "bad_tag", t,
                                                            t_wall_ns=tlm.header.t_wall_ns)]
            st.telemetry_rejected += 1
            if health:
                st.health_rejected += 1
                st.health_alerted += _alerted(core, vid)
        else:
            events += [(t, a) for a in core.on_telemetry(vid, wire_events.telemetry(tlm), t, authenticated=keyed)]
        for ev in context.get(k, ()):
            st.forged_context += 1
            if keyed:  # forged: no authenticator (the MITM never holds the Ed25519 keys)
                events += [(t, a) for a in core.on_auth_failure(vid, "context", "missing", t,
                                                                t_wall_ns=ev.header.t_wall_ns)]
                st.forged_rejected += 1
                st.forged_alerted += _alerted(core, vid)
            else:
                events += [(t, a) for a in core.on_context(vid, wire_events.context(ev), t, publisher_role=None)]
        if trace.flag("silent", k):
            st.operator_silent += 1
        else:
            events += [(t, a) for a in core.on_command(vid, wire_events.command(sent), t, authenticated=keyed)]
            if trace.flag("cmd_tampered", k):
                st.commands_tampered += 1
                refused = trace.flag("rejected", k)
                st.commands_refused += refused
                st.commands_executed += not refused and not trace.flag("lost", k)
        events += [(t, a) for a in core.flush_physics()]
        verdicts += stage.last_verdicts
        stage.last_verdicts = []
        if t >= next_sweep:
            next_sweep = t + SWEEP_S
            events += [(t, a) for a in core.sweep(t)[0]]
    return events, verdicts, core, st


def family_of(kind: AlertKind) -> str | None:
    for fam, kinds in FAMILIES.items():
        if kind in kinds:
            return fam
    return None


def _first_firings(events: Iterable[tuple[float, NewAlert]], vehicle_id: str) -> dict[str, tuple[float, AlertKind]]:
    seen: dict[str, tuple[float, AlertKind]] = {}
    for t, a in events:
        if a.status is AlertStatus.FIRING and a.vehicle_id == vehicle_id and a.fingerprint not in seen:
            seen[a.fingerprint] = (t, a.kind)
    return seen


def alert_starts(events: Iterable[tuple[float, NewAlert]], vehicle_id: str) -> dict[str, list[float]]:
    """Per detector family (and ``combined``, and each of :data:`VIEWS`): the start of each distinct firing
    alert of ``vehicle_id``.

    An alert starts when it is first raised as firing (the decision time ``t``); later updates of the
    same fingerprint are the same alert.
    """
    out: dict[str, list[float]] = {}
    for t, kind in _first_firings(events, vehicle_id).values():
        fam = family_of(kind)
        views = tuple(v for v, kinds in VIEWS.items() if kind in kinds)
        for name in ((fam,) if fam else ()) + views + ("combined",):
            out.setdefault(name, []).append(t)
    return {k: sorted(v) for k, v in out.items()}


def kind_starts(events: Iterable[tuple[float, NewAlert]], vehicle_id: str) -> dict[str, list[float]]:
    """The same per alert kind (``route.time_window``, ``physics.residual``, ...)."""
    out: dict[str, list[float]] = {}
    for t, kind in _first_firings(events, vehicle_id).values():
        out.setdefault(str(kind.value), []).append(t)
    return {k: sorted(v) for k, v in out.items()}


def driver_kind(spec: SimSpec) -> str:
    """The operator profile that drove ``spec`` (drawn from its driver seed exactly as the simulation draws it)."""
    return draw_driver(spec.effective_driver_profile, np.random.default_rng(spec.driver_seed))[0]


def _with_auth(trace: Trace, auth: AuthMode) -> Trace:
    """A stored or open-loop trace under ``auth`` (valid for insider and off, whose physics is the recorded
    one; and for runs nothing tampered with)."""
    if trace.spec.auth != auth:
        trace.spec = dataclasses.replace(trace.spec, auth=auth)
    return trace


def _trace(job: Job) -> Trace:
    if job.open_loop:
        from tod_lab.paper_protocol import open_loop_trace

        assert _DATASET is not None, "the paper's protocol replays a dataset's recordings"
        assert _AUTH != "outsider", "the paper's protocol replays recordings an outsider could not have made"
        return _with_auth(open_loop_trace(_DATASET, job.config, job.split, job.index), _AUTH)
    # stored runs replay as recorded; --resimulate re-simulates the maneuvers (a soak mission was one lane
    # of a fleet: alone it would draw other noise, so it always replays). A stored attacked run was recorded
    # with every command executed (insider or off): under an outsider it is re-simulated, the vehicle refusing
    # what fails its verification. Clean runs are the same under every mode (nothing is tampered with).
    stored = job.kind == "soak" or (job.kind == "clean" and not _RESIMULATE) or (
        job.kind == "attack" and not _RESIMULATE and _AUTH != "outsider")
    if stored and _DATASET is not None:
        return _with_auth(trace_from_dataset(_DATASET, job.config, job.split, job.index), _AUTH)
    assert job.spec is not None
    return simulate(dataclasses.replace(spec_from_record(job.spec), auth=_AUTH))


def run_job(job: Job) -> Result:
    assert _CALIBRATION is not None
    trace = _trace(job)
    spec = trace.spec
    attacked = [c.header.t_sim for c, a in zip(trace.sent, trace.attacked, strict=True) if a]
    res = Result(job, attacked[0] if attacked else None, trace.telemetry[-1].header.t_sim,
                 attacked[-1] if attacked else None, plant=spec.plant, driver=driver_kind(spec), auth=spec.auth)
    own = CONFIG_FEATURE_SET[job.config]
    for fs in job.feature_sets:
        events, verdicts, core, stats = replay_auth(trace, fs, _CALIBRATION, _CLASSIFIERS[fs])
        if verdicts:
            v = verdicts[0]
            exp = str(v.intersection.maneuver)
            margin = max(p for c, p in v.log_proba.items() if c != exp) - v.log_proba[exp]
            res.verdicts[fs] = (v.predicted, float(margin))
        for name, ts in alert_starts(events, spec.vehicle_id).items():
            res.starts[f"{name}:{fs}"] = ts
        if fs == own:
            res.auth_stats = stats
            res.kind_starts = kind_starts(events, spec.vehicle_id)
            tr = core.tracks.get(spec.vehicle_id)
            res.residual_peak = tr.residual_peak if tr is not None else 0.0
    return res


def run(jobs: list[Job], workers: int, progress: bool = True, data: Path | None = None,
        resimulate: bool = False, auth: AuthMode = DEFAULT_AUTH, calibration: Path | None = None) -> list[Result]:
    """Every job on ``workers`` processes (a rich progress bar), on a wire authenticated as ``auth``, with the
    residual ``calibration`` file (default: the shipped one); results in job order."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    results: list[Result] = []
    with Progress(TextColumn("[bold]eval"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  disable=not progress) as bar:
        task = bar.add_task("samples", total=len(jobs))
        if workers <= 1:
            init_worker(data, resimulate, auth, calibration)
            for j in jobs:
                results.append(run_job(j))
                bar.advance(task)
        else:
            with ProcessPoolExecutor(workers, mp_context=get_context("spawn"), initializer=init_worker,
                                     initargs=(data, resimulate, auth, calibration)) as pool:
                futures = [pool.submit(run_job, j) for j in jobs]
                for f in as_completed(futures):
                    results.append(f.result())
                    bar.advance(task)
    # as_completed order depends on the workers; the figures must not
    order = {job_key(j): n for n, j in enumerate(jobs)}
    results.sort(key=lambda r: order[job_key(r.job)])
    return results
