"""``tod bench fleet``: the fleet load test (issue 9 item 1).

``tod bench fleet --vehicles N --seconds S [--through-mitm] [--no-auth] [--json F]``

N vehicles replayed at 10 Hz (one Telemetry and one ControlCommand per vehicle per 100 ms, real
sizes: ~330 and ~150 bytes signed) from recordings the lab's closed-loop simulator makes at the
start (:mod:`tod_lab.fleet_wire`: clean drives and a few attacked ones: a 90 deg steering pulse and
a 45 deg stealth pulse), each vehicle under its own id, ``seq``, phase and time offset, with its
mission put and queryable, signed with the run's key file (auth on by default; ``--no-auth``).
Everything is a separate process on 127.0.0.1: a Zenoh router (``zenohd`` when installed, else
:mod:`tod_lab.fleet_router`), the generator(s) (:mod:`tod_lab.fleet_gen`), the real detector
``python -m tod_detector`` (SQLite in the run directory), with ``--through-mitm`` the real MITM
relay (``--insider``) between the generator and the detector for the telemetry.

Phases of one run, one after the other (never two consumers at once on 2 cores):

1. **detector**: missions installed first (waited for), then S seconds of traffic, then a drain of
   at most ``--drain`` seconds. Read off the detector's ``/metrics`` (polled every 0.5 s) and
   ``/proc``; alerts received on ``tod/*/alerts`` by the bench's own session (published right after
   they are stored).
2. **ceiling**: the same traffic into :mod:`tod_lab.fleet_sink` (subscribe + decode + discard, the
   exact lag of every message) on the same router.
3. **naive**: :mod:`tod_lab.fleet_naive`, the detector's per-message path in one thread, no transport.

Ingest lag, two measures: ``lag_hist_s`` is the detector's own histogram
``tod_detector_ingest_lag_seconds`` (every message, ``time.time_ns()`` after decoding minus the
header's ``t_wall_ns``, interpolated inside buckets that end at 2.5 s: a p99 beyond it is reported
as 2.5 with ``clipped``); ``lag_fifo_s`` is exact at any size: the ingest queue is FIFO, so at each
poll the message being handled is the ``D``-th sent, ``D`` = messages the detector has finished
(accepted + rejected + overflowed), and its lag is the poll time minus when the generators had
sent ``D`` messages (their cumulative count per 5 ms slot). Percentiles over the polls of the run
(time-weighted, resolution ~5 ms + the poll's own latency).

JSON (``--json F``; also printed with ``--print-json``):

=================================  =======================================================================
field                              meaning
=================================  =======================================================================
``vehicles``, ``seconds``          N and S; ``msg_rate_nominal`` = 20 N messages/s
``auth``, ``through_mitm``         whether messages were signed (and required), whether the MITM relayed
``publishers``                     how the generators declared their publishers (``fleet_gen.PUBLISHERS``):
                                   ``services`` (telemetry batched, commands express, as the services do),
                                   ``express`` (every one express), ``batched`` (none express)
``express``                        whether every publisher was express (``publishers == "express"``)
``detector_source``                the measured detector package's path, git HEAD, uncommitted changes
``machine``                        ``cpus``, ``loadavg`` (1/5/15 min) before and after the run
``generator``                      ``processes``, ``cpu_pct`` (of one core), ``late_s`` (p50/p99/max behind
                                   its 5 ms schedule), ``published``/``nominal``
``detector.offered``               messages the generators published (telemetry + commands) in phase 1
``detector.accepted``              ``tod_detector_messages_total{result="accepted"}`` of those streams
``detector.lost``                  offered - accepted (so offered == accepted + lost)
``detector.lost_by_cause``         ``tod_detector_rejected_messages_total`` by reason (``overflow``: the
                                   ingest queue was full; ``auth``, ``stale``...), ``unaccounted``: the rest
                                   (still queued after the drain, or lost on the wire)
``detector.throughput_msgs_s``     accepted per second over the run and the drain
``detector.lag_s``                 the headline ingest lag p50/p99 (s): ``lag_hist_s`` unless clipped, else
                                   ``lag_fifo_s`` (``source`` says which)
``detector.lag_hist_s``            p50/p90/p99 (s) of the detector's histogram, ``clipped`` if p99 > 2.5 s
``detector.lag_fifo_s``            p50/p99/max (s) reconstructed from the FIFO order (see above)
``detector.queue_depth_max``       the largest ``tod_detector_queue_depth`` polled
``detector.cpu_pct``, ``rss_mb``   the detector process: CPU % of one core over the run, peak RSS (MB)
``detector.handled``               messages the ingest worker handled (accepted + rejected; overflowed ones
                                   never reached it)
``detector.us_per_msg_cpu``        detector CPU time / messages handled (its cost per message, transport,
                                   callback and API threads included; meaningful when saturated)
``detector.msgs_per_cpu_s``        handled / CPU seconds: the capacity of one core at this cost
``detector.alerts``                ``attacked`` vehicles, ``detected`` (an alert after the attack start),
                                   ``latency_s`` p50/p99/max (attack start as published -> alert received; the
                                   detection delay included), ``detection_delay_s`` and ``latency_over_delay_s``
                                   p50/p99/max (``latency_s`` split per attack, see below), ``trigger_unmatched``
                                   (detections whose triggering message was not found: left out of the split),
                                   ``earlier_alerts_skipped``, ``per_vehicle`` (``latency_s``, ``kind``, the split
                                   and ``trigger``: ``stream``, ``seq``, ``ticks_after_attack``),
                                   ``clean_vehicles_alerting`` and their alert kinds
``detector.alerts.replay``         the attacked vehicles replayed in-process with no transport
                                   (:func:`tod_lab.fleet_naive.replay_detections`): ``detected``,
                                   ``ticks_after_attack`` p50/p99/max of the first alert there, ``same_tick`` (the
                                   run's alert was raised on the same tick of the data), ``differ``, ``per_vehicle``
``detector.rest_alerts_s``         ``GET /api/v1/alerts?limit=100`` latency p50/p99/max (s), one request per
                                   poll during the traffic (an operator reading alerts), ``errors``,
                                   ``samples`` (every request's latency, s: runs are pooled for the REST target)
``detector.mitm_cpu_pct``          with ``--through-mitm``: the MITM process's CPU % of one core over the run
``detector.router_cpu_pct``        the Zenoh router process's CPU % of one core over the run (for sizing routers)
``detector.missions_installed``    vehicles with a mission installed before the traffic started (of N; waited
                                   for at most 120 s, ``missions_install_s``)
``ceiling``                        the sink: ``offered``, ``decoded``, ``lost``, ``lag_s`` (exact p50/p99/
                                   max), ``cpu_pct``, ``us_per_msg_cpu``
``naive``                          :mod:`tod_lab.fleet_naive`'s figures (``msgs_per_cpu_s``, ``us_per_msg``)
``ratios``                         ``detector_vs_ceiling`` (accepted/decoded in the same traffic),
                                   ``detector_capacity_vs_ceiling`` (messages per CPU second, detector / sink),
                                   ``detector_capacity_vs_naive`` (messages per CPU second, detector / naive)
``wall_s``                         the whole run
=================================  =======================================================================

Attack -> alert latency, split (issue 9's target is "p99 <= 200 ms above the detection delay"). Every message's
header carries the wall time it was published (``t_wall_ns``, stamped by the generator); the detector stores an
alert with ``starts_at`` = the ``t_wall_ns`` of the message it was raised on (the telemetry it was handling, or
the last one before the tick's batched turn check), and publishes that stored alert on ``tod/<v>/alerts``. The
generator keeps every published tick of the attacked vehicles (both messages' ``seq`` and ``t_wall_ns``) and the
attack start (the stamp of the first attacked tick's telemetry), so for each attack, on the same clock:
``detection_delay_s`` = triggering message's stamp - attack start (the data's own time: how long the attack had
to show before a check fired, ticks of 100 ms plus the generator's jitter; ``trigger.ticks_after_attack`` counts
the ticks) and ``latency_over_delay_s`` = alert received - triggering message's stamp = ``latency_s`` -
``detection_delay_s`` (what the system adds: transport, queue, decoding, checks, store, the alert's publication).
The triggering message is looked up by the alert's ``starts_at_wall_ns`` (within 1 ms; ticks are 100 ms apart),
so the split is exact per alert and needs nothing extra from the detector; an alert whose ``starts_at`` is a
message before the attack (an update of an earlier alert) is not counted as the attack's detection. A cross-check
(``detector.alerts.replay``): the attacked vehicles' recordings replayed tick by tick through the detector's
per-message path with no transport say at which tick of the data each attack is first alerted; the run's
triggering tick should be the same (it differs when the run lost or shed that vehicle's messages). With 1-10
attacked vehicles per run, p99 is the worst attack: pool runs (``--attacked 10``) for a better tail.

``--json`` with an existing file holding ``{"runs": [...]}`` appends this run (docs/bench/fleet.json
collects the sizes); ``tod bench fleet --plot F`` draws its lag p99 and loss against N beside it (``F`` with
``.png``). ``--shards K`` (K > 1): K partitioned detectors sharing the fleet, one killed with SIGKILL mid-run,
the takeover measured (:mod:`tod_lab.bench_shards`, its JSON documented there; the detector phase only).
Bounded in time: each phase has a deadline; a process that does not answer in time fails the run.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import textwrap
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import httpx
import numpy as np
import zenoh
from prometheus_client.parser import text_string_to_metric_families
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

from tod_cli.metrics import histogram_summary
from tod_cli.processes import die_with_parent
from tod_common import keyring
from tod_common.zenoh_io import free_port, make_config
from tod_lab import fleet_naive, fleet_wire
from tod_proto import keys, tod_pb2

STREAMS = (keys.TELEMETRY, keys.CMD_OPERATOR)
POLL_S = 0.5
LAG_CLIP_S = 2.5
CLK_TCK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


@dataclass
class Options:
    vehicles: int = 100
    seconds: float = 20.0
    shards: int = 1
    through_mitm: bool = False
    auth: bool = True
    json: Path | None = None
    generators: int = 0  # 0 = one per 1,000 vehicles
    attacked: int = -1  # -1 = 1 % of the fleet, at least 1, at most 10
    drain_s: float = 10.0
    ceiling: bool = True
    naive: bool = True
    progress: bool = True
    log_dir: Path | None = None
    print_json: bool = False
    label: str = ""
    profile: Path | None = None  # run the detector under cProfile, stats written here
    publishers: str = "services"  # the generators' publishers (fleet_gen.PUBLISHERS): as the services declare them


def parse_args(argv: list[str]) -> Options:
    p = argparse.ArgumentParser(prog="tod bench fleet", description="fleet load test: N vehicles at 10 Hz over a "
                                "Zenoh router into the real detector, beside the bare ceiling and the naive baseline")
    p.add_argument("--vehicles", type=int, default=100, metavar="N")
    p.add_argument("--seconds", type=float, default=20.0, metavar="S", help="traffic per phase (5..75 s)")
    p.add_argument("--shards", type=int, default=1, metavar="K",
                   help="K partitioned detector processes, one killed mid-run (takeover; tod_lab.bench_shards)")
    p.add_argument("--through-mitm", action="store_true", help="telemetry relayed by the real MITM (--insider)")
    p.add_argument("--no-auth", action="store_true", help="no message authentication (default: signed, required)")
    p.add_argument("--json", type=Path, default=None, metavar="F", help="write (or append to {runs: [...]}) here")
    p.add_argument("--print-json", action="store_true")
    p.add_argument("--generators", type=int, default=0, help="generator processes (default: one per 1,000 vehicles)")
    p.add_argument("--attacked", type=int, default=-1, help="attacked vehicles (default: 1 %%, 1..10)")
    p.add_argument("--drain", type=float, default=10.0, help="max seconds for the detector to drain its queue")
    p.add_argument("--no-ceiling", action="store_true", help="skip the sink phase")
    p.add_argument("--no-naive", action="store_true", help="skip the naive baseline")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--log-dir", type=Path, default=None, help="keep the run directory (logs, SQLite) here")
    p.add_argument("--label", default="")
    p.add_argument("--profile-detector", type=Path, default=None, metavar="FILE",
                   help="run the detector under cProfile (its ingest thread; ~2x slower) and write the stats here")
    p.add_argument("--no-express", action="store_true",
                   help="every generator publisher without express, so Zenoh batches per link (the services "
                        "batch telemetry and send commands express)")
    p.add_argument("--all-express", action="store_true",
                   help="every generator publisher express (one frame per message: the services before telemetry "
                        "was batched)")
    ns = p.parse_args(argv)
    if not 1 <= ns.vehicles <= 20_000:
        p.error("--vehicles must be in 1..20000")
    if not 5.0 <= ns.seconds <= 75.0:
        p.error("--seconds must be in [5, 75]")
    if not 1 <= ns.shards <= 16:
        p.error("--shards must be in 1..16")
    if ns.shards > 1 and ns.through_mitm:
        p.error("--shards with --through-mitm: not supported (the shards measure the detectors alone)")
    return Options(ns.vehicles, ns.seconds, ns.shards, ns.through_mitm, not ns.no_auth, ns.json, ns.generators,
                   ns.attacked, ns.drain, not ns.no_ceiling, not ns.no_naive, not ns.no_progress, ns.log_dir,
                   ns.print_json, ns.label, ns.profile_detector,
                   "batched" if ns.no_express else "express" if ns.all_express else "services")


# -- /proc and /metrics ------------------------------------------------------------------------------

def proc_cpu_s(pid: int) -> float:
    """utime + stime of a process (all its threads), seconds."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def proc_rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return 0.0


Samples = dict[tuple[str, frozenset[tuple[str, str]]], float]


def parse_metrics(text: str) -> Samples:
    out: Samples = {}
    for fam in text_string_to_metric_families(text):
        for s in fam.samples:
            out[(s.name, frozenset(s.labels.items()))] = float(s.value)
    return out


def metric(samples: Samples, name: str, **labels: str) -> float:
    want = set(labels.items())
    return sum(v for (n, lab), v in samples.items() if n == name and want <= lab)


def by_label(samples: Samples, name: str, label: str) -> dict[str, float]:
    out: dict[str, float] = {}
    for (n, lab), v in samples.items():
        if n == name and v:
            key = dict(lab).get(label, "")
            out[key] = out.get(key, 0.0) + v
    return out


def done_count(samples: Samples) -> float:
    """Messages of the replayed streams the detector has finished with: handled (any result) or overflowed."""
    handled = sum(metric(samples, "tod_detector_messages_total", stream=s) for s in STREAMS)
    return handled + metric(samples, "tod_detector_rejected_messages_total", reason="overflow")


def fifo_lags(polls: list[tuple[float, float]], timelines: list[list[tuple[float, int]]], t0: float,
              total: float) -> list[float]:
    """Lag of the message being handled at each poll ``(wall time, done count)`` (see the module doc)."""
    if not timelines or not polls:
        return []
    grid = np.arange(0.0, max(tl[-1][0] for tl in timelines if tl) + 0.01, 0.001) if any(timelines) else None
    if grid is None:
        return []
    sent = np.zeros_like(grid)
    for tl in timelines:
        if tl:
            ts = np.array([t for t, _ in tl])
            cs = np.array([c for _, c in tl], dtype=float)
            sent += np.interp(grid, ts, cs, left=0.0)
    out = []
    for t, d in polls:
        if d <= 0 or d >= total:
            continue
        i = int(np.searchsorted(sent, d, side="left"))
        if i >= len(grid):
            continue
        out.append(max(0.0, (t - t0) - float(grid[i])))
    return out


def missions_installed(http: httpx.Client, url: str) -> int:
    """The vehicles the detector at ``url`` has a mission for (not its accepted mission messages: a vehicle's put
    and the reply to the detector's query for it are both accepted)."""
    r = http.get(f"{url}/api/v1/vehicles")
    r.raise_for_status()
    return sum(1 for v in r.json()["items"] if v.get("mission_id"))


def pct(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


# -- processes ---------------------------------------------------------------------------------------

class Proc:
    """A child process with its log in the run directory; SIGTERM then SIGKILL on stop."""

    def __init__(self, name: str, args: list[str], run_dir: Path, env: dict[str, str] | None = None,
                 pipes: bool = False) -> None:
        self.name = name
        self.log_path = run_dir / f"{name}.log"
        self._log: IO[bytes] = self.log_path.open("wb")
        self.proc = subprocess.Popen(
            args, stdout=subprocess.PIPE if pipes else self._log, stderr=self._log,
            stdin=subprocess.PIPE if pipes else subprocess.DEVNULL,
            env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})},
            preexec_fn=die_with_parent if sys.platform == "linux" else None)  # never orphaned

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def expect(self, word: str, timeout: float) -> None:
        """Wait for a line ``word`` on the child's stdout (its readiness)."""
        assert self.proc.stdout is not None
        import selectors

        sel = selectors.DefaultSelector()
        sel.register(self.proc.stdout, selectors.EVENT_READ)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if sel.select(timeout=0.2):
                line = self.proc.stdout.readline()
                if line.strip() == word.encode():
                    return
                if not line:
                    break
            if not self.alive():
                break
        raise RuntimeError(f"{self.name} not {word} within {timeout:g} s; see {self.log_path}:\n"
                           + self.log_path.read_text(errors="replace")[-2000:])

    def say(self, line: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(line.encode() + b"\n")
        self.proc.stdin.flush()

    def close_stdin(self) -> None:
        if self.proc.stdin is not None and not self.proc.stdin.closed:
            self.proc.stdin.close()

    def wait(self, timeout: float) -> int:
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            raise RuntimeError(f"{self.name} did not finish within {timeout:g} s; see {self.log_path}") from None

    def stop(self, timeout: float = 10.0) -> None:
        if self.alive():
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)
        for f in (self.proc.stdin, self.proc.stdout):
            if f is not None and not f.closed:
                f.close()
        self._log.close()


def start_router(run_dir: Path, endpoint: str) -> Proc:
    if shutil.which("zenohd"):
        port = endpoint.rsplit(":", 1)[1]
        r = Proc("router", ["zenohd", "--no-multicast-scouting", "-l", endpoint,
                            "--rest-http-port", "none"], run_dir)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:  # zenohd prints no readiness line: wait for the port
            with contextlib.suppress(OSError), __import__("socket").create_connection(("127.0.0.1", int(port)), 0.2):
                return r
            time.sleep(0.1)
        raise RuntimeError("zenohd did not listen in time")
    r = Proc("router", [sys.executable, "-m", "tod_lab.fleet_router", endpoint], run_dir, pipes=True)
    r.expect("ready", 20)
    return r


class AlertTap:
    """The bench's own Zenoh session: every alert published on ``tod/*/alerts`` with its receipt time."""

    def __init__(self, endpoint: str) -> None:
        self.session: Any = zenoh.open(make_config("client", connect=[endpoint]))
        self.got: list[tuple[int, str, bytes]] = []
        self.sub: Any = self.session.declare_subscriber(keys.wildcard(keys.ALERTS), self._on)

    def _on(self, sample: Any) -> None:  # list.append only: never blocks
        self.got.append((time.time_ns(), str(sample.key_expr), sample.payload.to_bytes()))

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


# -- the run -----------------------------------------------------------------------------------------

@contextlib.contextmanager
def _progress(opts: Options) -> Iterator[Progress]:
    prog = Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.fields[info]}"),
                    TimeRemainingColumn(), console=Console(stderr=True), transient=False,
                    disable=not opts.progress)
    with prog:
        yield prog


def _generators(opts: Options, run_dir: Path, endpoint: str, recs_path: Path, keys_path: Path | None,
                phase: str, n_attacked: int, attack_fracs: tuple[float, ...] = ()) -> list[tuple[Proc, Path]]:
    """``attack_fracs``: where generator ``j``'s attacks start in the run (``attack_fracs[j % len]``; default
    fleet_gen's 40 %)."""
    g = opts.generators or max(1, math.ceil(opts.vehicles / 1000))
    g = min(g, opts.vehicles)
    out = []
    for j in range(g):
        first, last = (j * opts.vehicles) // g, ((j + 1) * opts.vehicles) // g
        stats = run_dir / f"gen-{phase}-{j}.json"
        args = [sys.executable, "-m", "tod_lab.fleet_gen", "--connect", endpoint, "--recordings", str(recs_path),
                "--vehicles", str(opts.vehicles), "--first", str(first), "--last", str(last),
                "--seconds", str(opts.seconds), "--attacked", str(n_attacked), "--stats", str(stats)]
        if keys_path is not None:
            args += ["--keys-file", str(keys_path)]
        if opts.through_mitm and phase == "detector":
            args.append("--through-mitm")
        if phase != "detector":
            args.append("--no-mission-put")
        args += ["--publishers", opts.publishers]
        if attack_fracs:
            args += ["--attack-frac", str(attack_fracs[j % len(attack_fracs)])]
        out.append((Proc(f"gen-{phase}-{j}", args, run_dir, pipes=True), stats))
    for p, _ in out:
        p.expect("ready", 120)
    return out


def _go(gens: list[tuple[Proc, Path]], lead_s: float = 1.0) -> float:
    t0 = time.time() + lead_s
    for p, _ in gens:
        p.say(f"go {t0:.6f}")
    return t0


def _gen_stats(gens: list[tuple[Proc, Path]], timeout: float) -> list[dict[str, Any]]:
    out = []
    for p, path in gens:
        p.wait(timeout)
        out.append(json.loads(path.read_text()))
        p.stop()
    return out


def _gen_summary(stats: list[dict[str, Any]], seconds: float) -> dict[str, Any]:
    return {
        "processes": len(stats),
        "published": sum(s["published"] for s in stats), "nominal": sum(s["nominal"] for s in stats),
        "cpu_pct": round(100 * sum(s["cpu_s"] for s in stats) / seconds, 1),
        "late_s": {k: round(max(s["late_s"][k] for s in stats), 4) for k in ("p50", "p99", "max")},
        "mission_queries": sum(s["mission_queries"] for s in stats),
    }


@dataclass(frozen=True)
class RunDir:
    """A run's directory (``own``: a temporary one the run deletes) and, with authentication, its key file."""

    path: Path
    own: bool
    keys_path: Path | None
    ring: keyring.Keyring | None

    @property
    def env_keys(self) -> dict[str, str]:
        """The key file's environment for the processes of the run (none without authentication)."""
        return {"TOD_KEYS_FILE": str(self.keys_path) if self.keys_path else "", "TOD_KEYS": ""}


def prepare_run_dir(opts: Options, prefix: str) -> RunDir:
    """The run directory (``--log-dir`` or a temporary one), emptied of an earlier run's store, and a fresh key
    file in it when the run authenticates."""
    own = opts.log_dir is None
    path = Path(tempfile.mkdtemp(prefix=prefix)) if own else opts.log_dir
    assert path is not None
    path.mkdir(parents=True, exist_ok=True)
    for old in path.glob("alerts.sqlite*"):  # a kept run directory: a fresh store each run
        old.unlink()
    keys_path = ring = None
    if opts.auth:
        keys_path = path / "keys.json"
        keyring.write_key_file(keys_path, keyring.generate(), overwrite=True)
        ring = keyring.read_key_file(keys_path)
    return RunDir(path, own, keys_path, ring)


def run_header(opts: Options, load_before: tuple[float, float, float], *, through_mitm: bool) -> dict[str, Any]:
    """The first fields of a run's JSON: what was run, on which detector, on what machine."""
    return {"label": opts.label, "vehicles": opts.vehicles, "seconds": opts.seconds,
            "msg_rate_nominal": 20 * opts.vehicles, "auth": opts.auth, "through_mitm": through_mitm,
            "publishers": opts.publishers, "express": opts.publishers == "express",
            "detector_source": detector_source(),
            "machine": {"cpus": os.cpu_count(), "loadavg_before": [round(x, 2) for x in load_before]}}


def run(opts: Options) -> dict[str, Any]:
    t_start = time.monotonic()
    load_before = os.getloadavg()
    rd = prepare_run_dir(opts, "tod-fleet-")
    own_dir, run_dir, keys_path, ring, env_keys = rd.own, rd.path, rd.keys_path, rd.ring, rd.env_keys
    n = opts.vehicles
    n_attacked = opts.attacked if opts.attacked >= 0 else min(10, max(1, n // 100))
    out = run_header(opts, load_before, through_mitm=opts.through_mitm)
    procs: list[Proc] = []
    with _progress(opts) as prog:
        task = prog.add_task("recording drives", total=None, info="")
        rec_s = max(opts.seconds + 40.0, fleet_wire.ATTACK_AT_S + opts.seconds) + 5.0
        recs = fleet_wire.record(seconds=rec_s)
        fleet_wire.self_check(recs, ring)
        recs_path = run_dir / "recordings.pickle"
        fleet_wire.save(recs, recs_path)
        prog.update(task, total=1, completed=1, description="recorded drives",
                    info=f"{len(recs)} x {len(recs[0]) / 10:.0f} s")
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        router = start_router(run_dir, endpoint)
        procs.append(router)
        try:
            out["detector"], out["generator"] = _detector_phase(opts, prog, run_dir, endpoint, recs, recs_path,
                                                                keys_path, env_keys, n_attacked, procs)
            if opts.ceiling:
                out["ceiling"] = _ceiling_phase(opts, prog, run_dir, endpoint, recs_path, keys_path, n_attacked)
        finally:
            for p in reversed(procs):
                p.stop()
        alerts = out["detector"]["alerts"]
        if alerts["attacked"]:
            t = prog.add_task("detection delay replay", total=None, info="attacked vehicles, in-process")
            try:
                replay = fleet_naive.replay_detections(recs, ring, vehicles=n, seconds=opts.seconds,
                                                       attacked=n_attacked)
                alerts["replay"] = compare_replay(alerts, replay)
            except Exception as exc:  # the detector's per-message API changed: say so, keep the rest
                alerts["replay"] = {"error": f"{type(exc).__name__}: {exc}"}
            prog.update(t, total=1, completed=1, info=f"{alerts['replay'].get('same_tick')} same tick")
        if opts.naive:
            t = prog.add_task("naive baseline", total=None, info="in-process, no transport")
            try:
                out["naive"] = fleet_naive.run(recs, ring, vehicles=min(n, 200), ticks=50)
            except Exception as exc:  # the detector's per-message API changed: say so, keep the rest
                out["naive"] = {"error": f"{type(exc).__name__}: {exc}"}
            prog.update(t, total=1, completed=1, info=f"{out['naive'].get('msgs_per_cpu_s')} msg/CPU-s")
    out["ratios"] = _ratios(out)
    out["machine"]["loadavg_after"] = [round(x, 2) for x in os.getloadavg()]
    out["wall_s"] = round(time.monotonic() - t_start, 1)
    out["run_dir"] = None if own_dir else str(run_dir)
    if own_dir:
        shutil.rmtree(run_dir, ignore_errors=True)
    return out


def _detector_phase(opts: Options, prog: Progress, run_dir: Path, endpoint: str, recs: list[fleet_wire.Recording],
                    recs_path: Path, keys_path: Path | None, env_keys: dict[str, str], n_attacked: int,
                    procs: list[Proc]) -> tuple[dict[str, Any], dict[str, Any]]:
    n = opts.vehicles
    api = free_port()
    url = f"http://127.0.0.1:{api}"
    prof = ["-m", "cProfile", "-o", str(opts.profile)] if opts.profile is not None else []
    det = Proc("detector", [sys.executable, *prof, "-m", "tod_detector", "--connect", endpoint, "--api-port", str(api),
                            "--db", str(run_dir / "alerts.sqlite"), "--max-vehicles", str(max(1000, n + 100))],
               run_dir, env={**env_keys, "TOD_DETECTOR_TOKEN": secrets.token_urlsafe(24),
                             "TOD_DETECTOR_TOKEN_FILE": "", "TOD_DETECTOR_LOG_LEVEL": "WARNING"})
    procs.append(det)
    http = httpx.Client(timeout=5.0)
    _wait(lambda: _status(http, f"{url}/readyz") == 200, 60, "detector ready", det)
    mitm: Proc | None = None
    if opts.through_mitm:
        mport = free_port()
        mitm = Proc("mitm", [sys.executable, "-m", "tod_mitm_proxy", "--connect", endpoint, "--api-port", str(mport),
                             "--max-vehicles", str(max(1024, n + 100)), *(["--insider"] if opts.auth else [])],
                    run_dir, env={**env_keys, "TOD_MITM_TOKEN": secrets.token_urlsafe(24), "TOD_MITM_TOKEN_FILE": ""})
        procs.append(mitm)
        _wait(lambda: _status(http, f"http://127.0.0.1:{mport}/readyz") == 200, 60, "MITM ready", mitm)
    tap = AlertTap(endpoint)
    try:
        task = prog.add_task("detector: starting generators", total=None, info="")
        gens = _generators(opts, run_dir, endpoint, recs_path, keys_path, "detector", n_attacked)
        procs.extend(p for p, _ in gens)
        prog.update(task, description="detector: missions", total=n, completed=0)
        t_missions = time.monotonic()
        deadline = t_missions + 120
        installed = 0.0
        while time.monotonic() < deadline:
            installed = float(missions_installed(http, url))
            prog.update(task, completed=installed, info=f"{installed:.0f}/{n} installed")
            if installed >= n:
                break
            time.sleep(0.5)
        missions_s = time.monotonic() - t_missions
        base = parse_metrics(http.get(f"{url}/metrics").text)
        alerts_before = len(tap.got)
        t0 = _go(gens)
        cpu0: float | None = None
        mitm_cpu0 = router_cpu0 = 0.0
        router = next((p for p in procs if p.name == "router"), None)
        prog.update(task, description=f"detector: {n} vehicles", total=opts.seconds, completed=0)
        polls: list[tuple[float, float]] = []
        rest_lat: list[float] = []
        rest_err: list[int] = []
        qmax = rss = 0.0
        end = t0 + opts.seconds
        drain_end = end + opts.drain_s
        last_done, still = -1.0, 0
        offered_nominal = 20 * n * round(opts.seconds * 10) / 10
        while True:
            now = time.time()
            if cpu0 is None and now >= t0:
                cpu0 = proc_cpu_s(det.pid)
                mitm_cpu0 = proc_cpu_s(mitm.pid) if mitm is not None else 0.0
                router_cpu0 = proc_cpu_s(router.pid) if router is not None else 0.0
            if not det.alive():
                raise RuntimeError(f"the detector died; see {det.log_path}")
            t_req = time.time()
            s = parse_metrics(http.get(f"{url}/metrics").text)
            t_poll = (t_req + time.time()) / 2  # the counters were read between the request and the reply
            if t0 <= t_poll <= end:  # an operator reading alerts while the fleet streams in
                r0 = time.perf_counter()
                if _status(http, f"{url}/api/v1/alerts?limit=100") == 200:
                    rest_lat.append(time.perf_counter() - r0)
                else:
                    rest_err.append(1)
            d = done_count(s) - done_count(base)
            polls.append((t_poll, d))
            qmax = max(qmax, metric(s, "tod_detector_queue_depth"))
            rss = max(rss, proc_rss_mb(det.pid))
            acc = sum(metric(s, "tod_detector_messages_total", stream=st, result="accepted") for st in STREAMS)
            prog.update(task, completed=min(opts.seconds, max(0.0, t_poll - t0)),
                        info=f"{acc:.0f} accepted, queue {metric(s, 'tod_detector_queue_depth'):.0f}")
            if t_poll >= end:
                if d >= offered_nominal or t_poll >= drain_end:
                    break
                still = still + 1 if d == last_done else 0
                if still >= 3 and t_poll >= end + 2.0:  # nothing more arrives
                    break
            last_done = d
            time.sleep(max(0.0, POLL_S - (time.time() - t_poll)))
        t_end = time.time()
        cpu = proc_cpu_s(det.pid) - (cpu0 if cpu0 is not None else 0.0)
        mitm_cpu = proc_cpu_s(mitm.pid) - mitm_cpu0 if mitm is not None and cpu0 is not None else None
        router_cpu = proc_cpu_s(router.pid) - router_cpu0 if router is not None and cpu0 is not None else None
        gstats = _gen_stats(gens, timeout=opts.seconds + 30)
        for p, _ in gens:
            procs.remove(p)
        time.sleep(0.3)
        final = parse_metrics(http.get(f"{url}/metrics").text)
        text = http.get(f"{url}/metrics").text
    finally:
        tap.close()
        http.close()
        for p in [p for p in procs if p.name in ("detector", "mitm")]:  # the next phase has the router alone
            p.stop()
            procs.remove(p)
    offered = sum(g["published"] for g in gstats)

    def delta(name: str, **labels: str) -> float:
        return metric(final, name, **labels) - metric(base, name, **labels)

    accepted = sum(delta("tod_detector_messages_total", stream=st, result="accepted") for st in STREAMS)
    causes = {k: v - by_label(base, "tod_detector_rejected_messages_total", "reason").get(k, 0.0)
              for k, v in by_label(final, "tod_detector_rejected_messages_total", "reason").items()}
    causes = {k: int(v) for k, v in causes.items() if v > 0}
    lost = int(offered - accepted)
    causes["unaccounted"] = lost - sum(causes.values())
    hist = histogram_summary(text, "tod_detector_ingest_lag_seconds") or {}
    timelines = [g["timeline"] for g in gstats]
    fifo = fifo_lags(polls, timelines, t0, offered)
    span = max(1e-9, t_end - t0)
    overflow = metric(final, "tod_detector_rejected_messages_total", reason="overflow") - metric(
        base, "tod_detector_rejected_messages_total", reason="overflow")
    handled = done_count(final) - done_count(base) - overflow  # what the ingest worker handled
    detector = {
        "offered": offered, "accepted": int(accepted), "lost": lost, "lost_by_cause": causes,
        "throughput_msgs_s": round(accepted / span, 1),
        "lag_hist_s": {"p50": _r(hist.get("p50")), "p90": _r(hist.get("p90")), "p99": _r(hist.get("p99")),
                       "clipped": bool(hist) and (hist.get("p99") or 0.0) >= LAG_CLIP_S,
                       "note": "cumulative over the process (warm-up included); buckets end at 2.5 s"},
        "lag_s": _headline_lag(hist, fifo),
        "lag_fifo_s": {"p50": _r(pct(fifo, 50)), "p99": _r(pct(fifo, 99)), "max": _r(max(fifo, default=None)),
                       "polls": len(fifo)},
        "queue_depth_max": int(qmax),
        "cpu_pct": round(100 * cpu / span, 1), "rss_mb": round(rss, 1),
        "us_per_msg_cpu": round(cpu / handled * 1e6, 1) if handled else None,
        "msgs_per_cpu_s": round(handled / cpu, 1) if cpu > 0 else None,
        "missions_installed": int(installed), "missions_install_s": round(missions_s, 1),
        "handled": int(handled),
        "alerts": _alert_latency(tap.got[alerts_before:], gstats, n),
        "drain_s": round(max(0.0, t_end - (t0 + opts.seconds)), 2),
        "mitm_cpu_pct": None if mitm_cpu is None else round(100 * mitm_cpu / span, 1),
        "router_cpu_pct": None if router_cpu is None else round(100 * router_cpu / span, 1),
        "rest_alerts_s": {"p50": _r(pct(rest_lat, 50)), "p99": _r(pct(rest_lat, 99)),
                          "max": _r(max(rest_lat, default=None)),
                          "requests": len(rest_lat), "errors": len(rest_err),
                          "samples": [round(v, 5) for v in rest_lat]},
    }
    return detector, _gen_summary(gstats, opts.seconds)


def _headline_lag(hist: dict[str, Any], fifo: list[float]) -> dict[str, Any]:
    """The histogram's p50/p99 (every message, fine buckets) unless its p99 is past the last bucket; then the
    FIFO reconstruction (exact at any size, coarse below ~10 ms)."""
    if hist and (hist.get("p99") or 0.0) < LAG_CLIP_S:
        return {"p50": _r(hist.get("p50")), "p99": _r(hist.get("p99")), "source": "histogram"}
    return {"p50": _r(pct(fifo, 50)), "p99": _r(pct(fifo, 99)), "source": "fifo"}


def detector_source() -> dict[str, Any]:
    """Which detector code the run measured: its package path, the git HEAD and whether its tree had changes."""
    import importlib.util

    spec = importlib.util.find_spec("tod_detector")
    origin = str(Path(spec.origin).parent) if spec is not None and spec.origin else None
    info: dict[str, Any] = {"path": origin}
    with contextlib.suppress(OSError, subprocess.SubprocessError):
        root = Path(__file__).resolve().parents[3]
        info["git_head"] = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"],
                                          capture_output=True, text=True, timeout=5).stdout.strip()
        if origin is not None and origin.startswith(str(root)):
            st = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--", origin],
                                capture_output=True, text=True, timeout=5).stdout
            info["uncommitted_changes"] = bool(st.strip())
    return info


def _ceiling_phase(opts: Options, prog: Progress, run_dir: Path, endpoint: str, recs_path: Path,
                   keys_path: Path | None, n_attacked: int) -> dict[str, Any]:
    stats = run_dir / "sink.json"
    sink = Proc("sink", [sys.executable, "-m", "tod_lab.fleet_sink", "--connect", endpoint,
                         "--drain", str(opts.drain_s), "--stats", str(stats)], run_dir, pipes=True)
    try:
        sink.expect("ready", 30)
        time.sleep(0.5)  # the subscriptions reach the router
        task = prog.add_task("ceiling: starting generators", total=None, info="")
        gens = _generators(opts, run_dir, endpoint, recs_path, keys_path, "ceiling", n_attacked)
        try:
            t0 = _go(gens)
            cpu0 = None
            prog.update(task, description=f"ceiling: {opts.vehicles} vehicles", total=opts.seconds, completed=0)
            while (now := time.time()) < t0 + opts.seconds:
                if cpu0 is None and now >= t0:
                    cpu0 = proc_cpu_s(sink.pid)
                prog.update(task, completed=max(0.0, now - t0))
                time.sleep(0.25)
            gstats = _gen_stats(gens, timeout=opts.seconds + 30)
        finally:
            for p, _ in gens:
                p.stop()
        cpu = proc_cpu_s(sink.pid) - (cpu0 or 0.0)
        sink.close_stdin()
        sink.wait(opts.drain_s + 15)
        s = json.loads(stats.read_text())
    finally:
        sink.stop()
    offered = sum(g["published"] for g in gstats)
    decoded = int(s["decoded"])
    return {"offered": offered, "decoded": decoded, "lost": offered - decoded,
            "lost_by_cause": {"overflow": s["overflow"], "bad": s["bad"],
                              "unaccounted": offered - decoded - s["overflow"] - s["bad"]},
            "lag_s": {k: _r(v) for k, v in s["lag_s"].items()},
            "cpu_pct": round(100 * cpu / opts.seconds, 1),
            "us_per_msg_cpu": round(cpu / decoded * 1e6, 1) if decoded else None,
            "msgs_per_cpu_s": round(decoded / cpu, 1) if cpu > 0 else None,
            "generator": _gen_summary(gstats, opts.seconds)}


#: An alert's ``starts_at_wall_ns`` names the message it was raised on when it is within this of one of the
#: vehicle's published stamps (the store keeps microseconds; ticks are 100 ms apart).
TRIGGER_MATCH_NS = 1_000_000


def find_trigger(ticks: list[list[int]], starts_at_wall_ns: int) -> dict[str, Any] | None:
    """The published message whose ``t_wall_ns`` an alert's ``starts_at_wall_ns`` is: ``ticks`` are an attacked
    vehicle's published ticks (``fleet_gen``'s ``attacked_sent``: ``[k, telemetry seq, t_wall_ns, command seq,
    t_wall_ns]``); ``None`` when no stamp is within :data:`TRIGGER_MATCH_NS`."""
    best: tuple[int, dict[str, Any]] | None = None
    for k, tseq, tns, cseq, cns in ticks:
        for stream, seq, ns in ((keys.TELEMETRY, tseq, tns), (keys.CMD_OPERATOR, cseq, cns)):
            d = abs(ns - starts_at_wall_ns)
            if d <= TRIGGER_MATCH_NS and (best is None or d < best[0]):
                best = (d, {"k": k, "stream": stream, "seq": seq, "t_wall_ns": ns})
    return None if best is None else best[1]


def _alert_latency(got: list[tuple[int, str, bytes]], gstats: list[dict[str, Any]], n: int) -> dict[str, Any]:
    """Attack start -> first alert received, per attacked vehicle, split into the detection delay (attack start ->
    the publication of the message the alert was raised on, both on the stream's own ``t_wall_ns`` stamps) and
    the rest (that message's publication -> the alert received: transport, queue, processing, store)."""
    starts: dict[str, int] = {}
    sent: dict[str, dict[str, Any]] = {}
    for g in gstats:
        starts.update(g["attack_start_ns"])
        sent.update(g.get("attacked_sent", {}))
    first: dict[str, tuple[int, str, dict[str, Any] | None]] = {}
    clean: dict[str, list[str]] = {}
    earlier = 0
    for recv_ns, key, payload in got:
        vid = keys.parse_vehicle_key(key, keys.ALERTS)
        if vid is None:
            continue
        try:
            a = tod_pb2.Alert.FromString(payload)
        except Exception:
            continue
        if vid in starts:
            if recv_ns >= starts[vid] and vid not in first:
                v_sent = sent.get(vid)
                trig = find_trigger(v_sent["ticks"], a.starts_at_wall_ns) if v_sent else None
                if trig is not None and v_sent is not None and v_sent["attack_k"] is not None \
                        and trig["k"] < v_sent["attack_k"]:
                    earlier += 1  # raised on a message before the attack (an earlier alert's update): not this one
                    continue
                first[vid] = (recv_ns, a.kind, trig)
        else:
            clean.setdefault(vid, []).append(a.kind)
    lat = [(first[v][0] - starts[v]) / 1e9 for v in first]
    split = {v: _split(first[v][0], starts[v], first[v][2], sent[v]["attack_k"] if v in sent else None)
             for v in first}
    delay = [s["detection_delay_s"] for s in split.values() if s]
    over = [s["latency_over_delay_s"] for s in split.values() if s]
    kinds: dict[str, int] = {}
    for ks in clean.values():
        for k in ks:
            kinds[k] = kinds.get(k, 0) + 1
    return {"attacked": len(starts), "detected": len(first),
            "latency_s": {"p50": _r(pct(lat, 50)), "p99": _r(pct(lat, 99)), "max": _r(max(lat, default=None))},
            "detection_delay_s": {"p50": _r(pct(delay, 50)), "p99": _r(pct(delay, 99)),
                                  "max": _r(max(delay, default=None))},
            "latency_over_delay_s": {"p50": _r(pct(over, 50)), "p99": _r(pct(over, 99)),
                                     "max": _r(max(over, default=None))},
            "trigger_unmatched": sum(1 for s in split.values() if not s), "earlier_alerts_skipped": earlier,
            "per_vehicle": {v: {"latency_s": _r((first[v][0] - starts[v]) / 1e9), "kind": first[v][1],
                                **(split[v] or {"trigger": None})}
                            for v in sorted(first)},
            "clean_vehicles_alerting": len(clean), "clean_alert_kinds": kinds}


def compare_replay(alerts: dict[str, Any], replay: dict[str, Any]) -> dict[str, Any]:
    """The real run's triggering ticks against the in-process replay's (:func:`fleet_naive.replay_detections`):
    ``same_tick`` detections raised on the same tick of the data, ``differ`` the others ({vehicle: [run, replay]}
    in ticks after the attack), the replay's own delay ``ticks_after_attack`` p50/p99 and per vehicle."""
    mine = {v: (pv.get("trigger") or {}).get("ticks_after_attack") for v, pv in alerts["per_vehicle"].items()}
    theirs = {v: r["ticks_after_attack"] for v, r in replay["per_vehicle"].items()}
    both = [v for v in mine if mine[v] is not None and v in theirs]
    ticks = list(theirs.values())
    return {"definition": replay["definition"], "attacked": replay["attacked"], "detected": len(theirs),
            "ticks_after_attack": {"p50": _r(pct(ticks, 50)), "p99": _r(pct(ticks, 99)),
                                   "max": max(ticks, default=None)},
            "same_tick": sum(1 for v in both if mine[v] == theirs[v]),
            "differ": {v: [mine[v], theirs[v]] for v in both if mine[v] != theirs[v]},
            "per_vehicle": replay["per_vehicle"]}


def _split(recv_ns: int, start_ns: int, trig: dict[str, Any] | None, attack_k: int | None) -> dict[str, Any]:
    """One detection's latency as detection delay + the rest (empty when the triggering message is unknown)."""
    if trig is None:
        return {}
    return {"detection_delay_s": _r((trig["t_wall_ns"] - start_ns) / 1e9, 6),
            "latency_over_delay_s": _r((recv_ns - trig["t_wall_ns"]) / 1e9, 6),
            "trigger": {"stream": trig["stream"], "seq": trig["seq"],
                        "ticks_after_attack": None if attack_k is None else trig["k"] - attack_k}}


def _ratios(out: dict[str, Any]) -> dict[str, Any]:
    det, ceil, naive = out.get("detector", {}), out.get("ceiling", {}), out.get("naive", {})
    r: dict[str, Any] = {}
    if det and ceil and ceil.get("decoded"):
        r["detector_vs_ceiling"] = round(det["accepted"] / ceil["decoded"], 3)
    if det.get("msgs_per_cpu_s") and ceil.get("msgs_per_cpu_s"):
        r["detector_capacity_vs_ceiling"] = round(det["msgs_per_cpu_s"] / ceil["msgs_per_cpu_s"], 3)
    if det.get("msgs_per_cpu_s") and naive.get("msgs_per_cpu_s"):
        r["detector_capacity_vs_naive"] = round(det["msgs_per_cpu_s"] / naive["msgs_per_cpu_s"], 3)
    return r


def _r(v: float | None, nd: int = 4) -> float | None:
    return None if v is None else round(float(v), nd)


def _status(http: httpx.Client, url: str) -> int | None:
    try:
        return http.get(url).status_code
    except httpx.HTTPError:
        return None


def _wait(cond: Any, timeout: float, what: str, proc: Proc) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if not proc.alive():
            raise RuntimeError(f"{proc.name} exited; see {proc.log_path}:\n"
                               + proc.log_path.read_text(errors="replace")[-2000:])
        if cond():
            return
        time.sleep(0.1)
    raise RuntimeError(f"{what}: not within {timeout:g} s; see {proc.log_path}")


def render(out: dict[str, Any]) -> str:
    """The human summary of one run."""
    d, c, nv, g = out.get("detector", {}), out.get("ceiling", {}), out.get("naive", {}), out.get("generator", {})
    lines = [f"fleet {out['vehicles']} vehicles x {out['seconds']:g} s ({out['msg_rate_nominal']} msg/s nominal), "
             f"auth {'on' if out['auth'] else 'off'}{', through the MITM' if out['through_mitm'] else ''}"
             f", publishers {out.get('publishers', 'express' if out.get('express', True) else 'batched')}; "
             f"load average {out['machine']['loadavg_before']} -> {out['machine'].get('loadavg_after')}"]
    if g:
        lines.append(f"  generator: {g['processes']} process(es), {g['published']}/{g['nominal']} published, "
                     f"{g['cpu_pct']} % CPU, behind schedule p99 {g['late_s']['p99'] * 1e3:.1f} ms")
    if d:
        a = d["alerts"]
        lines += [
            f"  detector: offered {d['offered']}, accepted {d['accepted']}, lost {d['lost']} {d['lost_by_cause']}",
            f"            {d['throughput_msgs_s']} msg/s, lag (fifo) p50 {_ms(d['lag_fifo_s']['p50'])} "
            f"p99 {_ms(d['lag_fifo_s']['p99'])} max {_ms(d['lag_fifo_s']['max'])}; (histogram) p50 "
            f"{_ms(d['lag_hist_s']['p50'])} p99 {_ms(d['lag_hist_s']['p99'])}"
            f"{' CLIPPED at 2.5 s' if d['lag_hist_s']['clipped'] else ''}; queue max {d['queue_depth_max']}",
            f"            CPU {d['cpu_pct']} %, RSS {d['rss_mb']} MB, {d['us_per_msg_cpu']} us CPU/msg; "
            f"missions installed {d['missions_installed']}/{out['vehicles']} in {d['missions_install_s']} s"
            + (f"; MITM CPU {d['mitm_cpu_pct']} %" if d.get("mitm_cpu_pct") is not None else "")
            + (f"; router CPU {d['router_cpu_pct']} %" if d.get("router_cpu_pct") is not None else ""),
            f"            REST /api/v1/alerts p50 {_ms(d['rest_alerts_s']['p50'])} p99 {_ms(d['rest_alerts_s']['p99'])}"
            f" ({d['rest_alerts_s']['requests']} requests, {d['rest_alerts_s']['errors']} errors)",
            f"            attacks detected {a['detected']}/{a['attacked']}, attack -> alert p50 "
            f"{_ms(a['latency_s']['p50'])} p99 {_ms(a['latency_s']['p99'])}; clean vehicles alerting "
            f"{a['clean_vehicles_alerting']} {a['clean_alert_kinds']}"]
        if "latency_over_delay_s" in a:
            dd, ov = a["detection_delay_s"], a["latency_over_delay_s"]
            lines.append(f"            of which detection delay p50 {_ms(dd['p50'])} p99 {_ms(dd['p99'])}; above it "
                         f"(transport, queue, processing, store) p50 {_ms(ov['p50'])} p99 {_ms(ov['p99'])} "
                         f"max {_ms(ov['max'])}" + (f"; triggering message unknown for {a['trigger_unmatched']}"
                                                    if a.get("trigger_unmatched") else ""))
        rp = a.get("replay")
        if rp:
            lines.append(f"            replayed in-process: {rp['error']}" if "error" in rp else
                         f"            replayed in-process (no transport): {rp['detected']}/{rp['attacked']} detected, "
                         f"{rp['ticks_after_attack']['p50']}/{rp['ticks_after_attack']['p99']} ticks after the attack "
                         f"(p50/p99); the run's alert on the same tick for {rp['same_tick']}/{a['detected']}"
                         + (f", differ (run, replay) {rp['differ']}" if rp["differ"] else ""))
    if c:
        lines.append(f"  ceiling:  offered {c['offered']}, decoded {c['decoded']}, lost {c['lost']}, lag p50 "
                     f"{_ms(c['lag_s']['p50'])} p99 {_ms(c['lag_s']['p99'])}, CPU {c['cpu_pct']} %, "
                     f"{c['us_per_msg_cpu']} us CPU/msg")
    if nv:
        lines.append(f"  naive:    {nv.get('us_per_msg')} us CPU/msg ({nv.get('msgs_per_cpu_s')} msg/CPU-s)"
                     if "error" not in nv else f"  naive:    {nv['error']}")
    lines.append(f"  ratios:   {out.get('ratios')}")
    return "\n".join(lines)


def _ms(v: float | None) -> str:
    return "-" if v is None else f"{v * 1e3:.1f} ms"


def write_json(path: Path, out: dict[str, Any]) -> None:
    """Write ``out``, or append it to the ``runs`` of an existing ``{"runs": [...]}`` file."""
    doc: dict[str, Any] = {"runs": [out]}
    if path.exists():
        with contextlib.suppress(json.JSONDecodeError):
            old = json.loads(path.read_text())
            if isinstance(old, dict) and isinstance(old.get("runs"), list):
                doc = {**old, "runs": [*old["runs"], out]}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=1) + "\n")


def threading_main() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


def _terminate(signum: int, _frame: Any) -> None:
    raise KeyboardInterrupt(f"signal {signum}")  # unwinds through the finally blocks that stop the children


def plot(json_path: Path, png_path: Path | None = None) -> Path:
    """Ingest lag p99 and loss against N, one line per measured detector (its git HEAD) beside the same runs'
    ceiling, for every run in ``json_path`` (``{"runs": [...]}``); written beside it as ``<name>.png`` unless
    ``png_path``."""
    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tod_lab.bench_report import measured_detector

    runs = json.loads(json_path.read_text())["runs"]
    groups: dict[str, list[dict[str, Any]]] = {}
    for r in runs:
        groups.setdefault(measured_detector(r), []).append(r)

    def p99(rs: list[dict[str, Any]], part: str) -> list[float]:
        vals = [r.get(part, {}).get("lag_s", {}) for r in rs]
        return [float("nan") if not isinstance(v, dict) or v.get("p99") is None else float(v["p99"]) for v in vals]

    def loss(rs: list[dict[str, Any]], part: str) -> list[float]:
        return [100.0 * r[part]["lost"] / r[part]["offered"] if r.get(part) and r[part]["offered"] else float("nan")
                for r in rs]

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
    for i, (head, rs) in enumerate(groups.items()):
        rs = sorted(rs, key=lambda r: r["vehicles"])
        ns = [r["vehicles"] for r in rs]
        color = f"C{i}"
        a1.plot(ns, p99(rs, "detector"), "o-", color=color, label=f"detector at {head}")
        a1.plot(ns, p99(rs, "ceiling"), "s--", color=color, alpha=0.6, label=f"ceiling, same runs ({head})")
        a2.plot(ns, loss(rs, "detector"), "o-", color=color, label=f"detector at {head}")
        a2.plot(ns, loss(rs, "ceiling"), "s--", color=color, alpha=0.6, label=f"ceiling ({head})")
    a1.axhline(0.1, color="grey", lw=0.8, ls=":", label="target 100 ms")
    a1.set(xscale="log", yscale="log", xlabel="vehicles (10 Hz telemetry + commands)", ylabel="ingest lag p99 (s)")
    a2.set(xscale="log", xlabel="vehicles", ylabel="lost (% of offered)", ylim=(-2, 100))
    all_n = sorted({r["vehicles"] for r in runs})
    for a in (a1, a2):
        a.set_xticks(all_n, [str(n) for n in all_n])
        a.xaxis.set_minor_locator(matplotlib.ticker.NullLocator())
        a.grid(alpha=0.3)
        a.legend(fontsize=7)
    loads = "; ".join(f"{head}: " + ", ".join(f"{r['machine']['loadavg_before'][0]:g}"
                                              for r in sorted(rs, key=lambda r: r["vehicles"]))
                      for head, rs in groups.items())
    title = f"tod bench fleet on {runs[0]['machine']['cpus']} CPUs (1-min load average at start, by N: {loads})"
    fig.suptitle(textwrap.fill(title, 160), fontsize=8)  # one line per ~160 characters: every series' loads fit
    fig.tight_layout()
    out = png_path or json_path.with_suffix(".png")
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def main(argv: list[str]) -> int:
    if argv[:1] == ["--plot"] and len(argv) == 2:
        print(f"wrote {plot(Path(argv[1]))}")
        return 0
    opts = parse_args(argv)
    if threading_main():
        signal.signal(signal.SIGTERM, _terminate)
    try:
        if opts.shards > 1:
            from tod_lab import bench_shards

            out = bench_shards.run(opts)
        else:
            out = run(opts)
    except RuntimeError as exc:
        print(f"tod bench fleet: {exc}", file=sys.stderr)
        return 1
    if opts.shards > 1:
        from tod_lab import bench_shards

        print(bench_shards.render(out))
    else:
        print(render(out))
    if opts.print_json:
        print(json.dumps(out, indent=1))
    if opts.profile is not None and opts.profile.exists():
        import pstats

        print(f"detector profile (ingest thread, cProfile) in {opts.profile}; top 25 by own time:")
        pstats.Stats(str(opts.profile)).sort_stats("tottime").print_stats(25)
    if opts.json is not None:
        write_json(opts.json, out)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
