"""operator-sim imperative shell: the remote operator station on Zenoh.

Per vehicle it publishes the mission (a put at start plus a queryable), and on
every delivered telemetry sample it lets the closed-loop driver react and
publishes one ControlCommand on ``tod/<v>/cmd/operator`` (so commands run at the
10 Hz of the telemetry). Road-closure context events on ``tod/<v>/context`` make
the driver re-plan. Zenoh callbacks only enqueue; one worker thread does the rest.

Authentication (:mod:`tod_common.secoc`, with a key file): commands are signed with the
operator role's HMAC key, the mission (put and queryable replies) with its Ed25519 key;
telemetry and context events are verified, and one that fails is dropped (the driver
does not react to it), counted with reason ``auth``.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

from tod_common.badinput import ErrorLog, RejectCounter
from tod_common.secoc import AUTH_OFF, REJECT_REASON, AuthConfig, AuthError, AuthGate
from tod_common.zenoh_io import Inbox, Received, declare_publisher
from tod_operator_sim.cli import load_mission
from tod_operator_sim.driver import Driver, DriverStyle, Observation
from tod_operator_sim.mission import Mission, generate_mission, to_geojson
from tod_operator_sim.settings import OperatorSimSettings
from tod_proto import codec, keys, tod_pb2

log = logging.getLogger("tod.operator_sim")

#: Every reason of ``tod_operator_sim_rejected_messages_total`` (each series exists at 0 from the start).
REJECT_REASONS = (*codec.REASONS, "overflow", REJECT_REASON)
#: Every ``where`` of ``tod_operator_sim_internal_errors_total``: the input streams the worker handles.
ERROR_WHERES = (keys.TELEMETRY, keys.CONTEXT)
#: Every reason of ``tod_operator_sim_replans_total`` (the driver's :class:`~tod_operator_sim.driver.ReplanEvent`).
REPLAN_REASONS = ("closure", "deviation")


def parse_node(text: str) -> tuple[int, int]:
    i, sep, j = text.partition("_")
    if not sep or not i.isdigit() or not j.isdigit():
        raise ValueError(f"bad grid node id {text[:20]!r}: expected <i>_<j>")
    return int(i), int(j)


def load_missions(settings: OperatorSimSettings) -> dict[str, Mission]:
    out: dict[str, Mission] = {}
    for vid, src in settings.mission_sources().items():
        if src.startswith("seed:"):
            out[vid] = generate_mission(int(src.removeprefix("seed:")), vid)
        else:
            m = load_mission(Path(src))
            if m.vehicle_id != vid:
                raise ValueError(f"{src}: mission is for {m.vehicle_id!r}, not {vid!r}")
            out[vid] = m
    return out


class Metrics:
    def __init__(self, registry: CollectorRegistry) -> None:
        self.commands = Counter(
            "tod_operator_sim_commands_published_total", "Commands published", registry=registry
        )
        self.messages = Counter(
            "tod_operator_sim_messages_total",
            "Messages received, by stream and result",
            ["stream", "result"],
            registry=registry,
        )
        self.replans = Counter(
            "tod_operator_sim_replans_total", "Driver re-plans, by reason", ["reason"], registry=registry
        )
        for reason in REPLAN_REASONS:  # at 0 from the start
            self.replans.labels(reason=reason)
        self.completed = Gauge("tod_operator_sim_missions_completed", "Missions completed", registry=registry)
        self.reaction = Histogram(
            "tod_operator_sim_reaction_seconds",
            "Wall time from telemetry send to command publish",
            buckets=(0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.5),
            registry=registry,
        )
        self.rejected = RejectCounter(registry, "tod_operator_sim_rejected_messages_total", log,
                                      reasons=REJECT_REASONS)
        self.errors = ErrorLog(registry, "tod_operator_sim_internal_errors", log, wheres=ERROR_WHERES)


@dataclass
class Operator:
    """One vehicle's operator: its mission, driver and outgoing streams."""

    mission: Mission
    driver: Driver
    mission_msg: bytes
    cmd_pub: Any
    seq: int = 0
    replans_seen: int = 0
    completed: bool = False  # counted in tod_operator_sim_missions_completed


class OperatorSimService:
    def __init__(
        self,
        settings: OperatorSimSettings,
        session: zenoh.Session,
        registry: CollectorRegistry,
        missions: dict[str, Mission],
        auth: AuthConfig = AUTH_OFF,
        egress: zenoh.Session | None = None,
    ) -> None:
        """``egress``: the session the per-vehicle command publishers are declared on (default ``session``). Give it a
        session of its own: a session holding a declared publisher per vehicle pays for them on every sample it
        receives (``python -m tod_lab.bench_subscribers --vehicles 2000 --modes wild,wild+pubs,wild+pubs-apart``:
        ~4 -> ~41 µs CPU per received sample, ~4 on a second session)."""
        self.settings = settings
        self.session = session
        self.metrics = Metrics(registry)
        self.auth = AuthGate(auth, registry, "tod_operator_sim", self.metrics.rejected,
                             (keys.TELEMETRY, keys.CONTEXT), max_streams=max(4 * len(missions), 64))
        self.signer = auth.signer("operator")
        if self.signer is not None:
            for type_name in ("tod.v1.ControlCommand", "tod.v1.Mission"):
                if not self.signer.can_sign(type_name):
                    raise ValueError(f"the key file has no current operator key to sign {type_name} with")
        self.inbox = Inbox(maxsize=50_000, on_overflow=lambda s: self.metrics.rejected.reject("overflow", s))
        self.ops: dict[str, Operator] = {}
        self._decl: list[Any] = []
        self._queryable: Any = None  # one queryable on tod/*/mission answering for every vehicle
        self._completed = 0
        for vid, m in missions.items():
            rng = np.random.default_rng(settings.driver_seed(vid))
            driver = Driver(m, style=DriverStyle.for_profile(settings.driver_profile, rng), rng=rng)
            msg = tod_pb2.Mission(
                header=codec.header(vid, 0, 0.0), mission_id=m.mission_id, geojson=json.dumps(to_geojson(m))
            )
            self.ops[vid] = Operator(
                m,
                driver,
                msg.SerializeToString() if self.signer is None else self.signer.payload(msg, keys.MISSION),
                declare_publisher(egress if egress is not None else session,
                                  keys.vehicle_key(vid, keys.CMD_OPERATOR)),
            )

    def declare(self) -> None:
        for stream in (keys.TELEMETRY, keys.CONTEXT):
            self._decl.append(
                self.session.declare_subscriber(keys.wildcard(stream), self.inbox.callback(stream))
            )
        self._queryable = self.session.declare_queryable(keys.wildcard(keys.MISSION))
        for vid, op in self.ops.items():
            self.session.put(keys.vehicle_key(vid, keys.MISSION), op.mission_msg)

    def answer_queries(self) -> None:
        """Answer the mission queries with one reply per vehicle of ours that the query's key expression
        matches, each under the vehicle's own key: ``tod/<v>/mission`` gets its vehicle's mission, a wildcard
        ``tod/*/mission`` (discovery) every vehicle's. One queryable for the whole fleet, so a station with N
        missions does not poll N queryables per message."""
        q = self._queryable
        if q is None:
            return
        while (query := q.try_recv()) is not None:
            for vid in self._queried(str(query.key_expr)):
                query.reply(keys.vehicle_key(vid, keys.MISSION), self.ops[vid].mission_msg)

    def _queried(self, selector: str) -> list[str]:
        """Our vehicles whose mission key the query's key expression matches."""
        vid = keys.parse_vehicle_key(selector, keys.MISSION)
        if vid is not None:  # the common case, a single vehicle: no scan
            return [vid] if vid in self.ops else []
        try:
            ke = zenoh.KeyExpr(selector)
        except Exception:  # not a key expression we can match: nothing of ours
            return []
        return [v for v in self.ops if ke.intersects(zenoh.KeyExpr(keys.vehicle_key(v, keys.MISSION)))]

    def handle(self, item: Received) -> None:
        vid = keys.parse_vehicle_key(item.key, item.stream)
        if vid is None:
            self.metrics.rejected.reject("bad_vehicle_id", item.key[:80])
            return
        op = self.ops.get(vid)
        if op is None:
            self.metrics.messages.labels(stream=item.stream, result="unknown_vehicle").inc()
            return
        try:
            if item.stream == keys.CONTEXT:
                ev = codec.decode(tod_pb2.ContextEvent, item.payload, key_vehicle=vid)
                self.auth.check(ev, keys.CONTEXT)
                self.on_context(op, ev)
            else:
                tel = codec.decode(tod_pb2.Telemetry, item.payload, key_vehicle=vid)
                self.auth.check(tel, keys.TELEMETRY)
                self.on_telemetry(op, tel)
        except codec.BadMessage as exc:
            self.metrics.rejected.reject(exc.reason, exc.detail)
            self.metrics.messages.labels(stream=item.stream, result="rejected").inc()
            return
        except AuthError:  # counted by the gate
            self.metrics.messages.labels(stream=item.stream, result="rejected").inc()
            return
        self.metrics.messages.labels(stream=item.stream, result="accepted").inc()

    def on_context(self, op: Operator, ev: tod_pb2.ContextEvent) -> None:
        if ev.kind != tod_pb2.CONTEXT_KIND_ROAD_CLOSURE or not ev.active:
            return
        for edge in ev.closed_edges:
            try:
                a, b = parse_node(edge.from_node), parse_node(edge.to_node)
            except ValueError as exc:
                self.metrics.rejected.reject("malformed", str(exc))
                continue
            if not (op.mission.grid.contains(a) and op.mission.grid.contains(b)):
                self.metrics.rejected.reject("out_of_range", "closed edge outside the grid")
                continue
            try:
                replanned = op.driver.close_edge(a, b, ev.t_start)
            except ValueError as exc:  # e.g. two nodes that are not adjacent
                self.metrics.rejected.reject("out_of_range", str(exc))
                continue
            log.info(
                "%s: closure %s %s-%s, re-planned=%s",
                op.mission.vehicle_id,
                ev.event_id,
                edge.from_node,
                edge.to_node,
                replanned,
            )

    def on_telemetry(self, op: Operator, t: tod_pb2.Telemetry) -> None:
        x, y = op.mission.origin.to_xy(t.longitude_deg, t.latitude_deg)
        cmd = op.driver.observe(Observation(t.header.t_sim, x, y, t.heading_rad, t.velocity_mps))
        vid = op.mission.vehicle_id
        msg = tod_pb2.ControlCommand(
            header=codec.header(vid, op.seq, t.header.t_sim),
            steering_wheel_deg=cmd.sw_deg,
            accelerator_pct=cmd.accel_pct,
            brake_pct=cmd.brake_pct,
        )
        op.cmd_pub.put(msg.SerializeToString() if self.signer is None else self.signer.payload(msg, keys.CMD_OPERATOR))
        op.seq += 1
        self.metrics.commands.inc()
        self.metrics.reaction.observe(max(0.0, (time.time_ns() - t.header.t_wall_ns) / 1e9))
        for ev in op.driver.replans[op.replans_seen :]:
            self.metrics.replans.labels(reason=ev.reason).inc()
            log.info("%s: re-planned (%s) at t=%.1f from %s", vid, ev.reason, ev.t_sim, ev.from_node)
        op.replans_seen = len(op.driver.replans)
        if op.driver.completed and not op.completed:  # counted once per mission (O(1) per message, not O(N))
            op.completed = True
            self._completed += 1
            self.metrics.completed.set(self._completed)

    def run(self, stop: threading.Event) -> None:
        self.declare()
        while not stop.is_set():
            self.answer_queries()
            item = self.inbox.get(timeout=0.01)
            if item is None:
                continue
            try:
                self.handle(item)
            except Exception as exc:  # a driver bug must not take the operator station down
                self.metrics.errors.report(item.stream, exc, item.key[:80])
        for d in (*self._decl, *((self._queryable,) if self._queryable is not None else ())):
            d.undeclare()
