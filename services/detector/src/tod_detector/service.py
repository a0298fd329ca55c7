"""detector imperative shell: Zenoh ingest -> core -> repository -> Zenoh alerts.

Zenoh callbacks (and the drain threads of the unsharded wildcard subscribers,
:func:`tod_common.zenoh_io.subscribe_drained`) only copy the sample into a bounded
:class:`Inbox` (commands, telemetry, context, liveliness) or the :class:`MissionQueue`
(missions and the replies to mission queries); they never block and never call Zenoh.
One ingest worker decodes, runs the core and persists every alert through the repository
*before* handing it to the :class:`~tod_common.outbox.Outbox` that publishes it on
``tod/<v>/alerts`` from a thread of its own. Missions are parsed by their own
thread (:mod:`tod_detector.missions`), so the ingest worker never parses one and
never holds the lock longer than a message's checks; it only installs the parsed
reference. The REST API reads the repository and the vehicle views the ingest worker
publishes (:mod:`tod_detector.vehicle_views`: no lock shared with the hot path) after each batch while it keeps
up, every :data:`VIEWS_PERIOD_S` when saturated.

Authentication (:mod:`tod_common.secoc`): with a key file, every command, telemetry sample,
context event and mission is verified after decoding and before the core sees it; one that
fails is rejected with reason ``auth`` (``tod_detector_auth_failures_total{stream,reason}``
says why) and the core raises a deduplicated ``integrity.auth_failure`` alert
(``DetectorCore.on_auth_failure``). Messages that verified reach the core marked
authenticated (telemetry, commands) or with their signer role (context events).

Errors: input the service refuses is counted in
``tod_detector_rejected_messages_total{reason}``; an exception the code did not
expect (a bug) is counted in ``tod_detector_internal_errors_total{where}`` and
logged once per cause per interval, and the worker carries on. One alert that
cannot be stored or published never drops the others.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from functools import partial
from typing import Any

import zenoh
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

from tod_common.badinput import ErrorLog, RejectCounter
from tod_common.metrics_http import observe_many
from tod_common.outbox import Outbox
from tod_common.secoc import AUTH_OFF, REJECT_REASON, AuthConfig, AuthError, AuthGate, AuthTally, Verdict
from tod_common.zenoh_io import Drained, Inbox, Received, connected, subscribe_drained
from tod_detector import events, native
from tod_detector.alerts_wire import AlertSeqs, to_proto
from tod_detector.core import WHERE as CORE_WHERE
from tod_detector.core import DetectorCore, TooManyVehicles
from tod_detector.gcpolicy import FullPasses
from tod_detector.inflight import YIELD_SHARE, RequestsInFlight
from tod_detector.missions import MISSION_DUTY, MissionQueue, MissionWorker, Offer, Parsed
from tod_detector.model import Alert, AlertKind, AlertStatus, NewAlert
from tod_detector.repository import AlertQuery, AlertRepository
from tod_detector.shard_member import ShardMember
from tod_detector.shard_streams import ShardStreams
from tod_detector.sharding import AdoptionWatch, Inheritance
from tod_detector.vehicle_views import ViewPublisher
from tod_proto import codec, keys, tod_pb2

log = logging.getLogger("tod.detector")

ALIVE = keys.ALIVE  # inbox stream of a vehicle's liveliness token tod/<v>/alive that appeared
ALIVE_GONE = "alive/gone"  # inbox stream of a token's removal (a signal only)

STREAMS: dict[str, type[Any]] = {
    keys.CMD_OPERATOR: tod_pb2.ControlCommand,
    keys.TELEMETRY: tod_pb2.Telemetry,
    keys.CONTEXT: tod_pb2.ContextEvent,
}
LAG_BUCKETS = (0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5)
PROC_BUCKETS = (0.00002, 0.00005, 0.0001, 0.0002, 0.0005, 0.001, 0.002, 0.005, 0.01, 0.05)
PARSE_BUCKETS = (0.0001, 0.0005, 0.001, 0.005, 0.01, 0.05, 0.1, 0.25, 0.5, 1.0)
GC_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5)
#: The ``where`` of the shell's internal errors (the core adds its own, :data:`tod_detector.core.WHERE`).
WHERE = (*STREAMS, ALIVE, ALIVE_GONE, "mission", "mission.parse", "mission.handover", "physics", "sweep", "store",
         "publish", "undeclare", "batch", "shard", "views", "gc")
#: Every reason of ``tod_detector_rejected_messages_total`` (each series exists at 0 from the start).
REJECT_REASONS = (*codec.REASONS, "overflow", "too_many_vehicles", REJECT_REASON)
#: Stored alerts that may wait for the outbox's sender (the oldest is dropped, and counted, beyond).
ALERT_OUTBOX = 10_000
#: How long a stopping detector waits for its outbox to send what waits.
OUTBOX_CLOSE_S = 1.0
#: A vehicle without a mission is asked for it at most this often (wall seconds).
MISSION_ASK_INTERVAL_S = 10.0
#: At most this many vehicles still without a mission are asked again per sweep (every 0.5 s).
MISSION_REASKS_PER_SWEEP = 100
#: The ingest worker counts as stuck when its loop has not turned for this long (readiness).
INGEST_STALL_S = 10.0
#: Streams whose messages are authenticated (label values of tod_detector_auth_failures_total{stream}).
AUTH_STREAMS = (*STREAMS, keys.MISSION)
#: Mission authentication failures waiting for the ingest worker's alert (the mission worker finds them).
MAX_PENDING_AUTH_FAILURES = 1024
#: A telemetry sample received within this long after (or any time before) the inbox dropped one of its vehicle's
#: operator commands may echo that command: an unknown echo seq is then not counted (see DetectorCore.on_telemetry).
SHED_WINDOW_NS = 2_000_000_000
#: Most samples the ingest worker takes from the inbox at once (~40 ms of work at saturation: the physics
#: flush and the sweep run between batches).
INGEST_BATCH = 256
#: A saturated ingest worker (full batches) publishes the REST API's vehicle views this often (wall s): ~3 us
#: per vehicle touched (measured, ``tod bench memory``), so at most 4 per vehicle per second whatever its message
#: rate; the map's stream refreshes every 0.5 s. A worker that keeps up publishes after every batch.
VIEWS_PERIOD_S = 0.25


@dataclass
class _Batch:
    """What one batch of the ingest worker observed, exported once at its end (plain ints and lists)."""

    counts: dict[tuple[str, str], int] = field(default_factory=dict)  # (stream, result) -> messages
    lags: list[float] = field(default_factory=list)
    processing: list[float] = field(default_factory=list)
    vehicles: int | None = None
    skipped: int = 0  # messages of vehicles another shard owns
    yielded: float = 0.0  # seconds the worker waited for REST requests in flight
    auth: AuthTally = field(default_factory=AuthTally)  # verify times and verified counts

    def count(self, stream: str, result: str) -> None:
        k = (stream, result)
        self.counts[k] = self.counts.get(k, 0) + 1


class Metrics:
    def __init__(self, registry: CollectorRegistry, errors: ErrorLog | None = None) -> None:
        self.messages = Counter("tod_detector_messages_total",
                                "Messages received, by stream and result (accepted, rejected, superseded)",
                                ["stream", "result"], registry=registry)
        self.alerts = Counter("tod_detector_alerts_total", "Alerts raised or updated, by kind and status",
                              ["kind", "status"], registry=registry)
        for kind in AlertKind:  # every kind x status at 0 from the start, for rate() and the alerting rules
            for status in AlertStatus:
                self.alerts.labels(kind=str(kind), status=str(status))
        self.ingest_lag = Histogram("tod_detector_ingest_lag_seconds",
                                    "Wall time from a message's send (t_wall_ns) to its processing",
                                    buckets=LAG_BUCKETS, registry=registry)
        self.processing = Histogram("tod_detector_processing_seconds", "Processing time of one message",
                                    buckets=PROC_BUCKETS, registry=registry)
        self.mission_parse = Histogram("tod_detector_mission_parse_seconds",
                                       "Decode and parse time of one mission (mission worker)",
                                       buckets=PARSE_BUCKETS, registry=registry)
        self.vehicles = Gauge("tod_detector_vehicles", "Vehicles with live state", registry=registry)
        self.queue = Gauge("tod_detector_queue_depth", "Samples waiting for the ingest worker", registry=registry)
        self.outbox = Gauge("tod_detector_alert_outbox_depth", "Stored alerts waiting to be published on Zenoh",
                            registry=registry)
        self.unpublished = Counter("tod_detector_alerts_unpublished",
                                   "Stored alerts not published on Zenoh: the outbox was full (the oldest waiting "
                                   "is dropped) or closed; the REST API and the change feeds still have them",
                                   registry=registry)
        self.mission_queue = Gauge("tod_detector_mission_queue_depth", "Missions waiting to be parsed",
                                   registry=registry)
        self.mission_queries = Counter("tod_detector_mission_queries",
                                       "Mission queries sent to vehicles without a mission (first asks and asks again)",
                                       registry=registry)
        self.liveliness = Counter("tod_detector_liveliness_events_total",
                                  "Vehicle liveliness tokens (tod/<v>/alive) that appeared or went away",
                                  ["event"], registry=registry)
        self.shed_gaps = Counter("tod_detector_shed_gap_messages_total",
                                 "Messages missing from a stream's sequence because this detector's own ingest queue "
                                 "dropped them (overflow): counted here, never an integrity.stream_gap alert",
                                 ["stream"], registry=registry)
        self.shed_echoes = Counter("tod_detector_shed_echoes_excused_total",
                                   "Command echoes of a seq never seen, not counted against the vehicle because this "
                                   "detector had just dropped its commands (overflow)", registry=registry)
        self.shed_stale = Counter("tod_detector_shed_stale_excused_total",
                                  "Stale checks passed because this detector had just dropped the vehicle's telemetry "
                                  "(overflow); bounded by shed_stale_max_s after its last handled sample",
                                  registry=registry)
        self.numeric_resets = Counter("tod_detector_residual_numeric_resets_total",
                                      "Residual predictors reset because a state or score was not finite",
                                      registry=registry)
        self.rejected = RejectCounter(registry, "tod_detector_rejected_messages_total", log, reasons=REJECT_REASONS)
        self.errors = errors or ErrorLog(registry, "tod_detector_internal_errors_total", log)
        self.ingest_yield = Counter("tod_detector_ingest_yield_seconds",
                                    "Seconds the ingest worker waited (GIL released) for REST requests in flight",
                                    registry=registry)
        self.ingest_yield_refused = Counter("tod_detector_ingest_yield_refused",
                                            "Waits for REST requests in flight refused: the yield budget was spent",
                                            registry=registry)
        self.gc_full = Histogram("tod_detector_gc_full_pass_seconds",
                                 "Full passes of the cyclic garbage collector run by the ingest worker (they stop "
                                 "every thread)", buckets=GC_BUCKETS, registry=registry)
        for where in (*WHERE, *CORE_WHERE):  # every series exists from the start (at 0), for rate() alerts
            self.errors.count(where)
        build = native.status()
        self.core_build = Gauge("tod_detector_core_build_info",
                                "1 for how the detection core runs: mode compiled (mypyc) or interpreted, and the "
                                "reason when interpreted (forced, stale, absent)", ["mode", "reason"],
                                registry=registry)
        self.core_build.labels(mode=build.mode, reason=build.reason).set(1)


class DetectorService:
    def __init__(self, session: zenoh.Session, core: DetectorCore, repo: AlertRepository,
                 registry: CollectorRegistry, *, queue_size: int = 50_000, tick_s: float = 0.1,
                 errors: ErrorLog | None = None, mission_duty: float = MISSION_DUTY,
                 auth: AuthConfig = AUTH_OFF, shard: ShardMember | None = None,
                 adopt_grace_s: float = 30.0, shed_window_s: float = SHED_WINDOW_NS / 1e9,
                 yield_share: float = YIELD_SHARE, gc_full_period_s: float | None = None,
                 discovery: zenoh.Session | None = None,
                 mission_ask_interval_s: float = MISSION_ASK_INTERVAL_S) -> None:
        """``errors``: the internal-error log (also the core's ``on_error``); one is made when None.
        ``mission_duty``: the share of one core the mission worker may spend parsing.
        ``auth``: the keyring and whether authentication is required (off by default).
        ``shard``: this detector's membership of a shard group (None: it handles every vehicle); it then
        handles only the vehicles it owns and inherits the firing alerts of those it adopts, resolving the
        ones it does not see again within ``adopt_grace_s`` (:mod:`tod_detector.sharding`).
        ``shed_window_s``: how long after the inbox dropped a vehicle's commands its telemetry may echo them
        (:data:`SHED_WINDOW_NS`).
        ``yield_share``: the share of its wall time the ingest worker may spend waiting for the REST requests in
        flight (:attr:`requests`, counted by the API's middleware; :mod:`tod_detector.inflight`).
        ``gc_full_period_s``: while :meth:`run` runs, the cyclic collector's full passes are the ingest worker's,
        this often, off the REST requests (:mod:`tod_detector.gcpolicy`: process-wide; None leaves the collector
        alone).
        ``discovery``: the session that subscribes to the vehicles' liveliness tokens (default ``session``). Give
        it a session of its own: a Zenoh session with a liveliness subscriber matches every sample it receives
        against the tokens it knows (2,000 vans' tokens: 7.2 -> 166 µs CPU per received sample, 5.7 with them on
        a second session: ``python -m tod_lab.bench_subscribers --vehicles 2000 --modes
        wild,wild+tokens,wild+tokens-apart``).
        ``mission_ask_interval_s``: a vehicle without a mission is asked for it at most this often, and again at
        this interval while it has none (:meth:`sweep`)."""
        self.tick_s = tick_s
        self._shed_window_ns = int(shed_window_s * 1e9)
        self.session = session
        self.discovery = discovery if discovery is not None else session
        self.core = core
        self.repo = repo
        self.metrics = Metrics(registry, errors)
        self._resets_seen = 0  # core.numeric_resets already exported
        self._shed_seen: dict[str, int] = {}  # core.shed_gap_messages already exported
        self._shed_echoes_seen = 0
        self._stale_excused_seen = 0  # core.stale_excused already exported
        self.errors = self.metrics.errors
        #: the REST requests in flight (the API's InFlightGate counts them; the ingest worker yields to them)
        self.requests = RequestsInFlight(yield_share)
        self._refused_seen = 0
        self.full_gc = None if gc_full_period_s is None else FullPasses(gc_full_period_s)
        self.inbox = Inbox(maxsize=queue_size, on_overflow=lambda s: self.metrics.rejected.reject("overflow", s))
        self.lock = threading.Lock()  # guards the core (ingest and mission hand-over; the API reads self.views)
        #: the vehicle views the REST API reads (published by the ingest worker, see handle_batch and run)
        self.views = ViewPublisher()
        self._decl: list[Any] = []
        self._drains: list[Drained] = []  # the unsharded stream subscribers' drain threads
        #: alerts on their way to tod/<v>/alerts, sent by a thread of their own: undeclared puts (declared
        #: publishers cost the session per received sample) that never block the ingest worker
        self.outbox = Outbox(session, ALERT_OUTBOX, on_dropped=lambda _key: self.metrics.unpublished.inc(),
                             on_error=lambda key, exc: self.errors.report("publish", exc, key),
                             name="detector-alerts")
        self.seqs = AlertSeqs(max(4 * core.config.max_vehicles, 1024))
        self._asked: OrderedDict[str, float] = OrderedDict()  # vehicle -> when its mission was last asked
        self.mission_ask_interval_s = mission_ask_interval_s
        max_pending = max(core.config.max_vehicles, 64)
        self.missions = MissionQueue(max_pending)
        self._parsed: dict[str, Parsed] = {}  # parsed missions waiting for the ingest worker (latest wins)
        self._parsed_lock = threading.Lock()
        self._parsed_max = max_pending
        self.mission_worker = MissionWorker(
            self.missions, self._on_parsed, self._on_mission_rejected, self.errors.report,
            self.metrics.mission_parse.observe, duty=mission_duty)
        self._declared = False
        self._heartbeat = 0.0  # monotonic time of the ingest loop's last turn (0 = not running)
        self.auth = AuthGate(auth, registry, "tod_detector", self.metrics.rejected, AUTH_STREAMS,
                             max_streams=max(8 * core.config.max_vehicles, 1024))
        # mission auth failures found by the mission worker, alerted by the ingest worker: (vid, reason, wall ns)
        self._auth_failures: deque[tuple[str, str, int]] = deque(maxlen=MAX_PENDING_AUTH_FAILURES)
        self._auth_failures_lock = threading.Lock()
        self.shard = shard
        self.inherit = None if shard is None else Inheritance(shard.me, adopt_grace_s, 4 * core.config.max_vehicles)
        self._inherit_seen = (0, 0)  # inherit.continued, inherit.resolved already exported
        # sharded: per-vehicle subscribers of the vehicles this shard owns, and every vehicle it heard of
        self.streams = None if shard is None else ShardStreams(
            session, {s: self._stream_callback(s) for s in STREAMS}, core.config.max_vehicles, registry,
            self.errors.report, linger_s=core.config.idle_ttl_s)
        # vehicles whose firing alerts were loaded -> how many were firing (bounded)
        self._adopted: OrderedDict[str, int] = OrderedDict()
        # adopted vehicles whose load failed (the store unreachable), oldest first: retried at the shard ticks
        self._unloaded: OrderedDict[str, None] = OrderedDict()
        # adopted vehicles not heard yet: alerted stale if still silent stale_after_s after the adoption
        self.watch = None if shard is None else AdoptionWatch(core.config.stale_after_s, 4 * core.config.max_vehicles)
        # another shard's vehicles whose token went (forgotten) -> when (monotonic; bounded): adopted if their
        # shard dies within stale_after_s, so a van that drops its token as its shard dies is still watched
        self._tokens_went: OrderedDict[str, float] = OrderedDict()
        self._next_shard_check = 0.0

    # -- readiness ---------------------------------------------------------------------------------
    def readiness(self) -> dict[str, bool]:
        """``zenoh``: declared and connected to a router or peer right now; ``workers``: the ingest loop
        turns and the mission worker lives (for ``/readyz``, called from the API thread)."""
        ingest = self._heartbeat > 0.0 and time.monotonic() - self._heartbeat < INGEST_STALL_S
        checks = {"zenoh": self._declared and connected(self.session)
                  and (self.discovery is self.session or connected(self.discovery)),
                  "workers": ingest and self.mission_worker.alive() and all(d.alive() for d in self._drains)}
        if self.shard is not None:  # its group's members are known (start-up query done, token declared)
            checks["shard"] = self.shard.ready
        return checks

    # -- Zenoh edges (callbacks only enqueue) ------------------------------------------------------
    def declare(self) -> None:
        """Subscribe. Sharded, the vehicles' streams are subscribed per owned vehicle by the ingest worker
        (:mod:`tod_detector.shard_streams`); only missions and liveliness tokens stay wildcard (discovery)."""
        if self.shard is not None:  # members known before the first message is handled
            self.shard.declare()
        else:
            for stream in STREAMS:  # drained in batches: Zenoh's receive thread never waits for the GIL per sample
                self._drains.append(subscribe_drained(
                    self.session, keys.wildcard(stream), self._stream_callback(stream),
                    name=f"detector-rx-{stream.replace('/', '-')}",
                    on_error=partial(self._drain_error, stream)))
            self._decl.extend(self._drains)
        self._decl.append(self.session.declare_subscriber(keys.wildcard(keys.MISSION), self._on_mission_sample))
        self._decl.append(self.discovery.liveliness().declare_subscriber(
            keys.wildcard(ALIVE), self._on_alive, history=True))
        self._declared = True

    def _drain_error(self, stream: str, exc: Exception) -> None:  # a drain thread: counted, the drain goes on
        self.errors.report(stream, exc)

    def _stream_callback(self, stream: str) -> Any:
        return self.inbox.callback(stream, max_bytes=codec.MAX_PAYLOAD_BYTES, on_oversized=self._on_oversized)

    def _on_oversized(self, stream: str, size: int) -> None:  # Zenoh callback thread: count, never copy
        self.metrics.rejected.reject("oversized", f"{stream}: {size} bytes > {codec.MAX_PAYLOAD_BYTES}")
        self.metrics.messages.labels(stream=stream, result="rejected").inc()

    def _on_mission_sample(self, sample: Any) -> None:
        key = str(sample.key_expr)
        if self.streams is not None and self.shard is not None \
                and (vid := keys.parse_vehicle_key(key, keys.MISSION)) is not None:
            self.streams.discovered(vid)  # any shard's: known for a takeover; its own subscribed by the worker
            if not self.shard.membership.mine(vid):  # another shard's vehicle: never parsed here
                return
        self.offer_mission(Received(keys.MISSION, key, sample.payload.to_bytes(), time.time_ns()))

    def offer_mission(self, item: Received) -> None:
        """Queue one mission sample for the mission worker (never blocks; overflow and superseded are counted)."""
        res = self.missions.offer(item)
        if res is Offer.OVERFLOW:
            self.metrics.rejected.reject("overflow", keys.MISSION)
            self.metrics.messages.labels(stream=keys.MISSION, result="rejected").inc()
        elif res is Offer.SUPERSEDED:
            self.metrics.messages.labels(stream=keys.MISSION, result="superseded").inc()

    def _on_alive(self, sample: Any) -> None:
        stream = ALIVE_GONE if sample.kind == zenoh.SampleKind.DELETE else ALIVE
        try:
            self.inbox.put(Received(stream, str(sample.key_expr), b"", time.time_ns()))
        except queue.Full:  # counted like any inbox overflow
            self.metrics.rejected.reject("overflow", stream)

    def _ask_mission(self, vid: str, now: float) -> None:
        """Query the vehicle's mission, at most once per interval (the reply goes to the mission worker)."""
        last = self._asked.get(vid)
        if last is not None and now - last < self.mission_ask_interval_s:
            return
        self._asked[vid] = now
        self._asked.move_to_end(vid)
        while len(self._asked) > 4 * self.core.config.max_vehicles:
            self._asked.popitem(last=False)

        def on_reply(reply: Any) -> None:
            if reply.ok is not None:
                s = reply.ok
                self.offer_mission(Received(keys.MISSION, str(s.key_expr), s.payload.to_bytes(), time.time_ns()))

        self.metrics.mission_queries.inc()
        # called on Zenoh's thread (it only enqueues): a plain callable would get a Python thread per query. A direct
        # callback waits for the GIL on that thread (bench_subscribers --modes exact,exact-direct --busy: per-sample
        # streams starve), acceptable for a reply per mission, not for the streams (drained or plain callables)
        self.session.get(keys.vehicle_key(vid, keys.MISSION), zenoh.handlers.Callback(on_reply, indirect=False),
                         timeout=2.0)

    def _reask_missions(self, now: float) -> None:
        """Ask again the vehicles asked an interval ago that still have no mission (oldest first, bounded): one
        whose put and reply were both lost (a start-up burst) is otherwise asked again only when its telemetry
        comes, and one that has a token but does not drive yet, never. Those with a mission are forgotten."""
        due: list[str] = []
        for vid, t in self._asked.items():  # ordered by the last ask
            if now - t < self.mission_ask_interval_s or len(due) >= MISSION_REASKS_PER_SWEEP:
                break
            due.append(vid)
        if not due:
            return
        with self.lock:
            tracks = self.core.tracks
            missing = [vid for vid in due if (tr := tracks.get(vid)) is None or tr.ref is None]
        for vid in due:
            self._asked.pop(vid, None)
        for vid in missing:
            self._ask_mission(vid, now)

    # -- missions (parsed by the mission worker, installed here) -----------------------------------
    def _on_parsed(self, parsed: Parsed) -> None:  # mission worker thread
        try:
            self.auth.check(parsed.mission, keys.MISSION)
        except AuthError as exc:
            self.metrics.messages.labels(stream=keys.MISSION, result="rejected").inc()
            with self._auth_failures_lock:
                self._auth_failures.append((parsed.vehicle_id, exc.reason, time.time_ns()))
            return
        with self._parsed_lock:
            if parsed.vehicle_id in self._parsed:
                self.metrics.messages.labels(stream=keys.MISSION, result="superseded").inc()
            elif len(self._parsed) >= self._parsed_max:
                self.metrics.rejected.reject("overflow", keys.MISSION)
                self.metrics.messages.labels(stream=keys.MISSION, result="rejected").inc()
                return
            self._parsed[parsed.vehicle_id] = parsed

    def _on_mission_rejected(self, reason: str, detail: str) -> None:  # mission worker thread
        self.metrics.rejected.reject(reason, detail)
        self.metrics.messages.labels(stream=keys.MISSION, result="rejected").inc()

    def install_missions(self) -> list[Alert]:
        """Install the references parsed since the last call (cheap: no parsing under the lock), and alert the
        missions that failed authentication."""
        out = self._mission_auth_failures()
        with self._parsed_lock:
            if not self._parsed:
                return out
            ready, self._parsed = list(self._parsed.values()), {}
        accepted = 0
        try:
            for p in ready:
                if self.shard is not None:
                    if not self._owns(p.vehicle_id):  # it moved meanwhile
                        self.shard.skipped.inc()
                        continue
                    if p.vehicle_id not in self.core.tracks:
                        self._inherit(p.vehicle_id)
                t0 = time.perf_counter()
                try:
                    with self.lock:
                        new = self.core.on_reference(p.vehicle_id, p.reference, time.monotonic(),
                                                      geojson=p.mission.geojson)
                        self.metrics.vehicles.set(len(self.core.tracks))
                except TooManyVehicles:
                    self.metrics.rejected.reject("too_many_vehicles", p.vehicle_id)
                    self.metrics.messages.labels(stream=keys.MISSION, result="rejected").inc()
                    continue
                except ValueError as exc:  # a reference the core cannot use (the parser's bounds are tighter)
                    self.metrics.rejected.reject("malformed", f"mission: {exc}")
                    self.metrics.messages.labels(stream=keys.MISSION, result="rejected").inc()
                    continue
                accepted += 1
                self.views.touch(p.vehicle_id)
                out += self.raise_alerts(new)
                self.metrics.processing.observe(time.perf_counter() - t0)
        finally:
            if accepted:  # in the REST API's views before it is counted
                self._guarded("views", self.publish_views)
                self.metrics.messages.labels(stream=keys.MISSION, result="accepted").inc(accepted)
        return out

    def _mission_auth_failures(self) -> list[Alert]:
        with self._auth_failures_lock:
            if not self._auth_failures:
                return []
            failed, self._auth_failures = list(self._auth_failures), deque(maxlen=MAX_PENDING_AUTH_FAILURES)
        out: list[Alert] = []
        for vid, reason, wall_ns in failed:
            out += self.auth_failure(vid, keys.MISSION, reason, wall_ns)
        return out

    def auth_failure(self, vid: str, stream: str, reason: str, wall_ns: int) -> list[Alert]:
        """The core's deduplicated ``integrity.auth_failure`` alert for a message that failed authentication."""
        try:
            with self.lock:
                new = self.core.on_auth_failure(vid, stream, reason, time.monotonic(), t_wall_ns=wall_ns)
                self.metrics.vehicles.set(len(self.core.tracks))
        except TooManyVehicles:
            self.metrics.rejected.reject("too_many_vehicles", vid)
            return []
        self.views.touch(vid)
        return self.raise_alerts(new)

    def _verify(self, msg: Any, stream: str, tally: AuthTally | None = None) -> Verdict | str:
        """The message's verdict, or the failure reason (already counted; the rest in ``tally`` if given)."""
        try:
            return self.auth.check(msg, stream, tally)
        except AuthError as exc:
            return exc.reason

    # -- the ingest worker ---------------------------------------------------------------------------
    def handle(self, item: Received) -> list[Alert]:
        """One sample (a batch of one, :meth:`handle_batch`)."""
        return self.handle_batch((item,))

    def handle_batch(self, items: Sequence[Received]) -> list[Alert]:
        """Handle samples in order; the metrics of the batch are exported once at its end (counters by their
        total, histograms bucket by bucket, :func:`observe_many`). A sample whose handling raises is counted
        in the internal errors and never drops the others.

        A batch smaller than :data:`INGEST_BATCH` (the worker keeps up) publishes the vehicle views before its
        metrics are exported, so a message counted there is in the REST API's views; under saturation they are
        published every :data:`VIEWS_PERIOD_S` by :meth:`run`.

        Between messages, while a REST request is in flight, the worker waits for it (bounded:
        :meth:`RequestsInFlight.pause`) so the API's threads get the GIL without a forced switch."""
        b = _Batch()
        stored: list[Alert] = []
        requests = self.requests
        try:
            for item in items:
                if requests.count:  # an int read per message; the wait is rare and bounded
                    b.yielded += requests.pause()
                try:
                    stored += self._handle(item, b)
                except Exception as exc:  # never let one message take the batch (or the detector) down
                    self.errors.report(item.stream, exc)
        finally:
            if len(items) < INGEST_BATCH:
                self._guarded("views", self.publish_views)
            self._export(b)
        return stored

    def _export(self, b: _Batch) -> None:
        m = self.metrics
        if b.yielded:  # first: the waits of a batch are exported before its messages are counted
            m.ingest_yield.inc(b.yielded)
        if (refused := self.requests.refused) != self._refused_seen:
            m.ingest_yield_refused.inc(refused - self._refused_seen)
            self._refused_seen = refused
        for (stream, result), n in b.counts.items():
            m.messages.labels(stream=stream, result=result).inc(n)
        if b.lags:
            observe_many(m.ingest_lag, b.lags)
        if b.processing:
            observe_many(m.processing, b.processing)
        if b.vehicles is not None:
            m.vehicles.set(b.vehicles)
        if b.skipped and self.shard is not None:
            self.shard.skipped.inc(b.skipped)
        self.auth.export(b.auth)

    def _handle(self, item: Received, b: _Batch) -> list[Alert]:
        stream = item.stream
        if stream in (ALIVE, ALIVE_GONE):
            self._liveliness(item)
            return []
        t0 = time.perf_counter()
        vid = keys.parse_vehicle_key(item.key, stream)
        if vid is None:
            self.metrics.rejected.reject("bad_vehicle_id", item.key[:80])
            b.count(stream, "rejected")
            return []
        if self.shard is not None:
            if not self._owns(vid):
                b.skipped += 1
                return []
            if vid not in self.core.tracks:  # adopted (or new): continue its firing alerts, never duplicate them
                self._inherit(vid)
        try:
            msg = codec.decode(STREAMS[stream], item.payload, key_vehicle=vid)
        except codec.BadMessage as exc:
            self.metrics.rejected.reject(exc.reason, exc.detail)
            b.count(stream, "rejected")
            return []
        verdict = self._verify(msg, stream, b.auth)
        if isinstance(verdict, str):
            b.count(stream, "rejected")
            stored = self.auth_failure(vid, stream, verdict, item.recv_ns)
            b.processing.append(time.perf_counter() - t0)
            return stored
        b.lags.append(max(0.0, (time.time_ns() - msg.header.t_wall_ns) / 1e9))
        now = time.monotonic()
        try:
            with self.lock:
                known = vid in self.core.tracks
                if stream == keys.TELEMETRY:
                    commands_shed = self.inbox.dropped_since(keys.vehicle_key(vid, keys.CMD_OPERATOR),
                                                             item.recv_ns - self._shed_window_ns)
                    new = self.core.on_telemetry(vid, events.telemetry(msg), now, authenticated=verdict.authenticated,
                                                 shed=item.dropped_before, commands_shed=commands_shed)
                elif stream == keys.CMD_OPERATOR:
                    new = self.core.on_command(vid, events.command(msg), now, authenticated=verdict.authenticated,
                                               shed=item.dropped_before)
                else:
                    new = self.core.on_context(vid, events.context(msg), now, publisher_role=verdict.role)
                tr = self.core.tracks.get(vid)
                needs_mission = tr is not None and tr.ref is None
                b.vehicles = len(self.core.tracks)
        except TooManyVehicles:
            self.metrics.rejected.reject("too_many_vehicles", vid)
            b.count(stream, "rejected")
            return []
        self.views.touch(vid)
        if needs_mission and (not known or stream == keys.TELEMETRY):
            self._ask_mission(vid, now)
        b.count(stream, "accepted")
        stored = self.raise_alerts(new) if new else []
        b.processing.append(time.perf_counter() - t0)
        return stored

    def _liveliness(self, item: Received) -> None:
        """A vehicle's token appeared (ask for its mission unless it has one) or went away (a signal only:
        nothing is deleted; its state ages out like any idle vehicle's)."""
        vid = keys.parse_alive_key(item.key)
        if vid is None:
            self.metrics.rejected.reject("bad_vehicle_id", item.key[:80])
            return
        if item.stream == ALIVE_GONE:
            self.metrics.liveliness.labels(event="gone").inc()
            self._asked.pop(vid, None)  # not asked again while gone (its telemetry would ask)
            log.info("vehicle %s: liveliness token gone", vid)
            if self.streams is not None:
                self._token_gone(vid)
            return
        self.metrics.liveliness.labels(event="appeared").inc()
        if self.streams is not None:
            self.streams.known.heard(vid, alive=True)
            if not self._owns(vid):
                return
            self.streams.subscribe(vid, time.monotonic())
        with self.lock:
            tr = self.core.tracks.get(vid)
            has_mission = tr is not None and tr.ref is not None
        if not has_mission:
            self._ask_mission(vid, time.monotonic())

    def raise_alerts(self, new: list[NewAlert]) -> list[Alert]:
        """Persist, then publish, each alert; one that fails is counted and never drops the others."""
        out = []
        for a in new:
            if self.inherit is not None:
                a = self.inherit.route(a)
            try:
                alert, _created = self.repo.upsert(a)  # persisted before it is published
            except Exception as exc:
                self.errors.report("store", exc, f"{a.kind} alert of {a.vehicle_id}")
                continue
            self.metrics.alerts.labels(kind=str(alert.kind), status=str(alert.status)).inc()
            out.append(alert)
            log.info("alert %s %s %s %s: %s", alert.id, alert.vehicle_id, alert.kind, alert.status, alert.summary)
            try:
                self.publish(alert)
            except Exception as exc:
                self.errors.report("publish", exc, alert.id)
        return out

    def publish(self, alert: Alert) -> None:
        """Hand a stored alert to the outbox (its sequence number taken now: the wire order is this order)."""
        vid = alert.vehicle_id
        self.outbox.offer(keys.vehicle_key(vid, keys.ALERTS), to_proto(alert, self.seqs.next(vid)).SerializeToString())

    def _telemetry_shed(self, vid: str) -> bool:
        """Whether the inbox dropped telemetry of ``vid`` (its own overload) within the last stale interval."""
        since = time.time_ns() - int(self.core.config.stale_after_s * 1e9)
        return self.inbox.dropped_since(keys.vehicle_key(vid, keys.TELEMETRY), since)

    def sweep(self) -> list[Alert]:
        """The core's bounded sweep (stale alerts, idle eviction; a vehicle whose telemetry the inbox shed is not
        alerted stale for a while, :meth:`DetectorCore.sweep`)."""
        with self.lock:
            new, evicted = self.core.sweep(time.monotonic(), self._telemetry_shed)
            self.metrics.vehicles.set(len(self.core.tracks))
            resets, self._resets_seen = self.core.numeric_resets - self._resets_seen, self.core.numeric_resets
            shed = {s: n - self._shed_seen.get(s, 0) for s, n in self.core.shed_gap_messages.items()}
            self._shed_seen = dict(self.core.shed_gap_messages)
            echoes = self.core.shed_echoes_excused - self._shed_echoes_seen
            self._shed_echoes_seen = self.core.shed_echoes_excused
            excused = self.core.stale_excused - self._stale_excused_seen
            self._stale_excused_seen = self.core.stale_excused
        if resets > 0:
            self.metrics.numeric_resets.inc(resets)
        for s, n in shed.items():
            if n > 0:
                self.metrics.shed_gaps.labels(stream=s).inc(n)
        if echoes > 0:
            self.metrics.shed_echoes.inc(echoes)
        if excused > 0:
            self.metrics.shed_stale.inc(excused)
        self.views.touch_all(a.vehicle_id for a in new)  # stale marks
        self.views.touch_all(evicted)
        self._reask_missions(time.monotonic())
        for vid in evicted:
            self._asked.pop(vid, None)
            self._adopted.pop(vid, None)
            if self.streams is not None and not self.streams.known.alive(vid):  # gone: its token too
                self.streams.unsubscribe(vid)
                self.streams.known.forget(vid)
        return self.raise_alerts(new)

    def flush(self) -> list[Alert]:
        """The physics stage's batched model call for every window that became ready this tick."""
        t0 = time.perf_counter()
        with self.lock:
            new = self.core.flush_physics()
        if new:
            self.metrics.processing.observe(time.perf_counter() - t0)
        return self.raise_alerts(new)

    # -- partitioned detectors (tod_detector.sharding) -------------------------------------------------
    def _owns(self, vid: str) -> bool:
        """Whether this shard owns ``vid`` (a message of one it does not own is a late one after a release, or a
        mission: the vehicle is known from its discovery, :mod:`tod_detector.shard_streams`)."""
        assert self.shard is not None
        return self.shard.mine(vid)

    def _token_gone(self, vid: str) -> None:
        """A vehicle's token went: one without state here is forgotten (unsubscribed if it was this shard's);
        one with state stays subscribed until the core evicts it (:meth:`sweep`)."""
        assert self.streams is not None
        if vid in self.core.tracks:
            self.streams.known.heard(vid, alive=False)
            return
        if self.streams.known.alive(vid) and not self._owns(vid):
            self._tokens_went[vid] = time.monotonic()
            self._tokens_went.move_to_end(vid)
            while len(self._tokens_went) > 4 * self.core.config.max_vehicles:
                self._tokens_went.popitem(last=False)
        self.streams.unsubscribe(vid)
        self.streams.known.forget(vid)

    def _keep_subscribed(self, vid: str) -> bool:
        assert self.streams is not None
        return self.streams.known.alive(vid) or vid in self.core.tracks

    def _inherit(self, vid: str) -> int:
        """Load the vehicle's firing alerts from the shared store (its previous owner's) to continue them; how many
        alerts of it are firing (any kind: someone heard it, so its stream is vouched for, ``core.vouch``)."""
        assert self.shard is not None and self.inherit is not None
        if (seen := self._adopted.get(vid)) is not None:  # once per adoption (one refused stays untracked)
            return seen
        if self._unloaded:  # a load failed: queued behind it for the tick's retry (no store round trip per
            self._unload(vid, retry_first=False)  # message while the store is unreachable)
            return 0
        return self._load(vid)

    def _load(self, vid: str) -> int:
        assert self.shard is not None and self.inherit is not None
        try:
            firing = self.repo.query(AlertQuery(vehicle_id=vid, status=AlertStatus.FIRING), limit=100).items
        except Exception as exc:
            self.errors.report("store", exc, f"firing alerts of {vid}")
            self._unload(vid, retry_first=True)
            return 0
        self._adopted[vid] = len(firing)
        while len(self._adopted) > 4 * self.core.config.max_vehicles:
            self._adopted.popitem(last=False)
        if firing:
            with self.lock:
                self.core.vouch(vid)
        if (n := self.inherit.adopt(vid, firing, time.monotonic())) > 0:
            self.shard.inherited.labels(outcome="loaded").inc(n)
            log.info("vehicle %s: %d firing alert(s) inherited", vid, n)
        return len(firing)

    def _unload(self, vid: str, *, retry_first: bool) -> None:
        self._unloaded[vid] = None
        self._unloaded.move_to_end(vid, last=not retry_first)
        while len(self._unloaded) > 4 * self.core.config.max_vehicles:
            self._unloaded.popitem(last=False)

    def _retry_loads(self) -> None:
        """Load the firing alerts of the adopted vehicles whose load failed, oldest first, until one fails again
        (one failed store round trip per tick while it is unreachable)."""
        assert self.shard is not None
        while self._unloaded:
            vid, _ = self._unloaded.popitem(last=False)
            if self.shard.mine(vid) and vid not in self._adopted:
                self._load(vid)
                if vid in self._unloaded:  # failed again: the store is still unreachable
                    return

    def _silent_adoptions(self, now: float) -> list[Alert]:
        """The adopted vehicles whose window ended without their telemetry reaching this shard: the core's
        ``integrity.stream_gap`` stale alert for each one vouched for by its token (up at the adoption or now, or gone
        at most ``stale_after_s`` before the adoption: :meth:`_token_gone`, :meth:`_reshard`) or
        by a firing alert in the store (loaded here, so a stale alert the dead shard left firing is continued under
        its id); one known from a mission only is counted, not alerted (module doc of
        :mod:`tod_detector.sharding`: parity with an unsharded detector). A check waits while the inbox still
        holds a sample received before its window ended (this shard's backlog, not the vehicle's silence)."""
        assert self.shard is not None and self.streams is not None and self.watch is not None
        checks = self.shard.adopted_checks
        new: list[NewAlert] = []
        for a in self.watch.due(now, self.inbox.oldest_ns()):  # after the samples received within the window
            vid = a.vehicle_id
            if not self.shard.mine(vid):  # moved on meanwhile
                continue
            with self.lock:
                tr = self.core.tracks.get(vid)
                heard = tr is not None and tr.telemetry_samples > 0
            if heard:
                checks.labels(outcome="heard").inc()
                continue
            firing = self._inherit(vid)
            vouched_by = "token" if a.token or self.streams.known.alive(vid) else "firing_alerts" if firing else None
            if vouched_by is None:
                checks.labels(outcome="unvouched").inc()
                continue
            with self.lock:
                alert = self.core.adopted_silent(vid, a.wall_ns, self.shard.me, vouched_by)
            if alert is not None:
                checks.labels(outcome="stale").inc()
                log.warning("vehicle %s: adopted %.1f s ago and never heard: stale", vid, self.watch.window_s)
                new.append(alert)
        self.views.touch_all(x.vehicle_id for x in new)
        return self.raise_alerts(new)

    def shard_tick(self) -> list[Alert]:
        """Apply the shard group's joins and leaves (release the vehicles another member owns now, adopt the ones
        this one owns now), and resolve the inherited alerts whose grace period ended."""
        assert self.shard is not None and self.inherit is not None and self.streams is not None
        if self.shard.poll() is not None:
            self._reshard()
        now = time.monotonic()
        for vid in self.streams.drain():  # discovered by a mission sample
            if self.shard.mine(vid):
                self.streams.subscribe(vid, now)
        if now < self._next_shard_check:
            return []
        self._next_shard_check = now + 0.5
        self.streams.due(now, self._keep_subscribed)  # subscribed without a token or state for linger_s: gone
        self._retry_loads()
        out = self._silent_adoptions(now)
        out += self.raise_alerts(self.inherit.expired(now, datetime.now(UTC)))
        continued, resolved = self._inherit_seen
        self.shard.inherited.labels(outcome="continued").inc(self.inherit.continued - continued)
        self.shard.inherited.labels(outcome="resolved").inc(self.inherit.resolved - resolved)
        self._inherit_seen = (self.inherit.continued, self.inherit.resolved)
        self.shard.owned.set(len(self.core.tracks))
        return out

    def _reshard(self) -> None:
        assert self.shard is not None and self.inherit is not None and self.streams is not None
        assert self.watch is not None
        streams = self.streams
        with self.lock:  # released: dropped without alerts (no stale, no gap: the stream moved, it did not stop)
            released = [vid for vid in self.core.tracks if not self.shard.mine(vid)]
            for vid in released:
                self.core.release(vid)
            self.metrics.vehicles.set(len(self.core.tracks))
        self.views.touch_all(released)
        released_set = set(released)
        released += [vid for vid in list(streams) if vid not in released_set and not self.shard.mine(vid)]
        for vid in released:
            streams.unsubscribe(vid)  # a sample of it already queued is dropped by the ownership filter
            self._asked.pop(vid, None)
            self._adopted.pop(vid, None)
            self._unloaded.pop(vid, None)
            self.inherit.release(vid)
            self.watch.release(vid)
        adopted = [vid for vid in streams.known if vid not in streams and self.shard.mine(vid)]
        now = time.monotonic()
        wall_ns = time.time_ns()
        # forgotten when their token went, at most stale_after_s ago: online until just before their shard died
        window = self.core.config.stale_after_s
        went = [vid for vid, t in self._tokens_went.items()
                if now - t <= window and vid not in streams.known and self.shard.mine(vid)]
        for vid in went:
            self._tokens_went.pop(vid, None)
            streams.known.heard(vid, alive=False)
        adopted += went
        went_set = set(went)
        for vid in adopted:  # subscribed at once, all of them, before any mission is asked
            if streams.subscribe(vid, now):  # and watched: alerted stale if never heard (_silent_adoptions)
                token = streams.known.alive(vid) or vid in went_set
                self.watch.arm(vid, now, wall_ns, token)
                if token:
                    with self.lock:
                        self.core.vouch(vid)
        for vid in adopted:
            self._asked.pop(vid, None)
            self._ask_mission(vid, now)  # its telemetry creates the track; the mission is on its way already
        for vid in released:
            streams.known.heard(vid)  # known: adopted again if its new owner leaves
        self.shard.moved.labels(event="released").inc(len(released))
        self.shard.moved.labels(event="adopted").inc(len(adopted))
        log.warning("shard %s: members %s; %d vehicle(s) released, %d adopted", self.shard.me,
                    sorted(self.shard.membership.members), len(released), len(adopted))

    def publish_views(self) -> int:
        """Publish the views of the vehicles touched since the last call (the API reads them); how many."""
        return self.views.publish(self.core, self.lock)

    def _full_gc_tick(self) -> None:
        assert self.full_gc is not None
        if (pause := self.full_gc.tick(time.monotonic(), self.requests.count)) > 0.0:
            self.metrics.gc_full.observe(pause)

    def _guarded(self, where: str, fn: Any, *args: Any) -> None:
        try:
            fn(*args)
        except Exception as exc:  # never let one message or tick take the detector down
            self.errors.report(where, exc)

    def run(self, stop: threading.Event) -> None:
        self.mission_worker.start()
        self.declare()
        next_sweep = time.monotonic() + 0.5
        next_flush = time.monotonic() + self.tick_s
        next_views = time.monotonic()
        if self.full_gc is not None:
            self.full_gc.install()
        try:
            while not stop.is_set():
                self._heartbeat = time.monotonic()
                items = self.inbox.get_batch(INGEST_BATCH, timeout=min(0.1, self.tick_s))
                if items:
                    self._guarded("batch", self.handle_batch, items)
                self._guarded(keys.MISSION, self.install_missions)
                if time.monotonic() >= next_flush:
                    next_flush = time.monotonic() + self.tick_s
                    self._guarded("physics", self.flush)
                if time.monotonic() >= next_views:
                    next_views = time.monotonic() + VIEWS_PERIOD_S
                    self._guarded("views", self.publish_views)
                if self.shard is not None:
                    self._guarded("shard", self.shard_tick)
                if self.full_gc is not None:
                    self._guarded("gc", self._full_gc_tick)
                if time.monotonic() >= next_sweep:
                    self.metrics.queue.set(self.inbox.qsize())
                    self.metrics.mission_queue.set(self.missions.qsize())
                    self.metrics.outbox.set(self.outbox.qsize())
                    self._guarded("sweep", self.sweep)
                    next_sweep = time.monotonic() + 0.5
        finally:
            if self.full_gc is not None:
                self.full_gc.uninstall()
            self._heartbeat = 0.0
            self._declared = False
            self.mission_worker.stop()
            for d in self._decl:
                self._guarded("undeclare", d.undeclare)
            self._guarded("publish", self.outbox.close, OUTBOX_CLOSE_S)
            if self.streams is not None:
                self._guarded("undeclare", self.streams.close)
            if self.shard is not None:
                self._guarded("undeclare", self.shard.close)
