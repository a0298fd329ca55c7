"""vehicle-sim imperative shell: Zenoh in and out around the pure physics core.

One process simulates a fleet. Each vehicle joins the fleet when its mission
arrives (query at start-up, or a later put on ``tod/<v>/mission``) and is placed
at the route's start. Every 100 ms of simulation time (``0.1 / time_scale`` wall
seconds) the service runs one tick of the shared step loop
(:class:`tod_vehicle_sim.loop.StepLoop`, also what ``tod_lab.simulate`` runs): the
latest delivered command of each vehicle, the vectorized plant of its profile
(``--plant`` or a per-vehicle ``<id>:<config>:<plant>``; the van itself is drawn from
the profile's fleet by a seed from ``--seed`` and the vehicle id), sensor noise; then
it publishes the Telemetry.

Commands that stop arriving for ``command_timeout_s`` (sim) trigger a failsafe:
steering held, accelerator released, moderate braking, health DEGRADED.

Authentication (:mod:`tod_common.secoc`, with a key file): telemetry is signed with the
vehicle role's key; commands and missions are verified. A command that fails is not
executed: the vehicle behaves as if it was lost (the failsafe after ``command_timeout_s``
still applies), it is counted in ``tod_vehicle_sim_rejected_messages_total{reason="auth"}``,
``tod_vehicle_sim_auth_failures_total{stream,reason}`` and in the vehicle's
``Telemetry.commands_rejected_auth``, so the detector sees it.

Each vehicle announces itself with a Zenoh liveliness token ``tod/<v>/alive``,
declared when it joins the fleet (mission received, telemetry starts) and
undeclared on shutdown; it also vanishes when the process dies or loses its router.
An unexpected exception while handling a message or stepping the fleet is counted
in ``tod_vehicle_sim_internal_errors_total{where}`` and logged once per cause per
interval; the loop carries on.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import queue
import threading
import time
import zlib
from dataclasses import dataclass
from typing import Any

import numpy as np
import zenoh
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

from tod_common.badinput import ErrorLog, RejectCounter
from tod_common.clock import SIM_DT, Pacer
from tod_common.geo import GeoOrigin
from tod_common.secoc import AUTH_OFF, REJECT_REASON, AuthConfig, AuthError, AuthGate
from tod_common.zenoh_io import Inbox, Received, declare_telemetry_publisher
from tod_proto import codec, keys, tod_pb2
from tod_vehicle_sim.loop import FAILSAFE_BRAKE_PCT, StepLoop, VehicleSlot
from tod_vehicle_sim.physics import Controls
from tod_vehicle_sim.plant import World, draw_vehicle
from tod_vehicle_sim.settings import VehicleSimSettings

log = logging.getLogger("tod.vehicle_sim")

__all__ = ["ERROR_WHERES", "FAILSAFE_BRAKE_PCT", "LANE_OFFSET_M", "REJECT_REASONS", "Metrics", "VehicleSimService",
           "plant_seed", "start_pose"]

LANE_OFFSET_M = 2.0  # spawn on the right-hand lane

#: Every reason of ``tod_vehicle_sim_rejected_messages_total`` (each series exists at 0 from the start).
REJECT_REASONS = (*codec.REASONS, "overflow", REJECT_REASON)
#: Every ``where`` of ``tod_vehicle_sim_internal_errors_total``: the mission query, each input stream, the tick.
ERROR_WHERES = ("mission_query", keys.CMD_VEHICLE, keys.MISSION, "tick")


class Metrics:
    def __init__(self, registry: CollectorRegistry) -> None:
        self.telemetry = Counter("tod_vehicle_sim_telemetry_published_total", "Telemetry messages published",
                                 registry=registry)
        self.commands = Counter("tod_vehicle_sim_commands_total", "Commands received, by result", ["result"],
                                registry=registry)
        self.vehicles = Gauge("tod_vehicle_sim_vehicles", "Vehicles being simulated", registry=registry)
        self.failsafe = Gauge("tod_vehicle_sim_failsafe_vehicles", "Vehicles in command-timeout failsafe",
                              registry=registry)
        self.loop_lag = Histogram("tod_vehicle_sim_loop_lag_seconds", "How late each 10 Hz tick woke up",
                                  buckets=(0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.5),
                                  registry=registry)
        self.step_seconds = Histogram("tod_vehicle_sim_step_seconds", "Wall time of one fleet tick",
                                      buckets=(0.0001, 0.0005, 0.001, 0.002, 0.005, 0.01, 0.05, 0.1),
                                      registry=registry)
        self.rejected = RejectCounter(registry, "tod_vehicle_sim_rejected_messages_total", log, reasons=REJECT_REASONS)
        self.errors = ErrorLog(registry, "tod_vehicle_sim_internal_errors", log, wheres=ERROR_WHERES)


@dataclass
class Outlet:
    """A vehicle's Zenoh declarations."""

    publisher: Any
    token: Any = None  # liveliness token tod/<v>/alive


def plant_seed(seed: int, vehicle_id: str) -> int:
    """Which van of its profile's fleet a vehicle is: stable across runs and processes."""
    return (int(seed) * 1_000_003 + zlib.crc32(vehicle_id.encode())) & 0x7FFFFFFF


def start_pose(geojson_text: str) -> tuple[GeoOrigin, float, float, float]:
    """(origin, x, y, heading) on the right-hand lane at the start of the mission route."""
    doc = json.loads(geojson_text)
    if not isinstance(doc, dict) or doc.get("type") != "FeatureCollection":
        raise ValueError("mission is not a GeoJSON FeatureCollection")
    coords: list[Any] | None = None
    props: dict[str, Any] = {}
    for feat in doc.get("features", []):
        geom = feat.get("geometry") or {}
        if geom.get("type") == "LineString":
            coords = geom.get("coordinates")
            props = feat.get("properties") or {}
            break
    if not coords or len(coords) < 2:
        raise ValueError("mission has no route LineString with two points")
    (lon0, lat0), (lon1, lat1) = (float(c) for c in coords[0][:2]), (float(c) for c in coords[1][:2])
    if not all(math.isfinite(v) for v in (lon0, lat0, lon1, lat1)):
        raise ValueError("mission route has non-finite coordinates")
    o = props.get("origin")
    origin = (GeoOrigin(lon=float(o["lon"]), lat=float(o["lat"])) if isinstance(o, dict)
              else GeoOrigin(lon=lon0, lat=lat0))
    x0, y0 = origin.to_xy(lon0, lat0)
    x1, y1 = origin.to_xy(lon1, lat1)
    heading = math.atan2(y1 - y0, x1 - x0)
    # right-hand lane: offset to the right of the direction of travel
    x0 += LANE_OFFSET_M * math.sin(heading)
    y0 -= LANE_OFFSET_M * math.cos(heading)
    return origin, x0, y0, heading


class VehicleSimService:
    def __init__(self, settings: VehicleSimSettings, session: zenoh.Session, registry: CollectorRegistry,
                 auth: AuthConfig = AUTH_OFF, egress: zenoh.Session | None = None) -> None:
        """``egress``: the session the per-vehicle telemetry publishers and liveliness tokens are declared on
        (default ``session``). Give it a session of its own: a session holding a declared publisher per vehicle
        pays for them on every sample it receives (``python -m tod_lab.bench_subscribers --vehicles 2000 --modes
        wild,wild+pubs,wild+pubs-apart``: ~4 -> ~41 µs CPU per received sample, ~4 on a second session)."""
        self.settings = settings
        self.session = session
        self.egress = egress if egress is not None else session
        self.metrics = Metrics(registry)
        self.wanted = {vid: (config, plant) for vid, config, plant in settings.fleet()}
        self.inbox = Inbox(maxsize=50_000, on_overflow=lambda s: self.metrics.rejected.reject("overflow", s))
        self.loop = StepLoop(command_timeout_s=settings.command_timeout_s,
                             noise_rng=np.random.default_rng(settings.seed), world=World(settings.seed))
        self.outlets: list[Outlet] = []
        self.index: dict[str, int] = {}
        self._subs: list[Any] = []
        self._tlm_stream = keys.TELEMETRY if settings.telemetry_direct else keys.TELEMETRY_RAW
        self.auth = AuthGate(auth, registry, "tod_vehicle_sim", self.metrics.rejected, (keys.CMD_VEHICLE, keys.MISSION),
                             max_streams=4 * settings.max_vehicles)
        self.signer = auth.signer("vehicle")
        if self.signer is not None and not self.signer.can_sign("tod.v1.Telemetry"):
            log.warning("the key file has no current vehicle HMAC key: telemetry goes out unsigned")
            self.signer = None

    @property
    def slots(self) -> list[VehicleSlot]:
        return self.loop.slots

    # -- set-up -------------------------------------------------------------------------------------
    def declare(self) -> None:
        for stream in (keys.CMD_VEHICLE, keys.MISSION):
            self._subs.append(
                self.session.declare_subscriber(keys.wildcard(stream), self.inbox.callback(stream))
            )

    def request_missions(self) -> None:
        """Ask the mission queryable of each wanted vehicle that has none yet, without waiting: the replies
        land in the inbox from the query callbacks (a fleet of N vehicles costs N non-blocking queries,
        not N round trips of the tick thread)."""
        for vid in self.wanted:
            if vid in self.index:
                continue
            key = keys.vehicle_key(vid, keys.MISSION)
            try:
                self.session.get(key, self._on_mission_reply, timeout=2.0)
            except zenoh.ZError as exc:  # router not reachable yet
                log.debug("mission query for %s failed: %s", vid, exc)
            except Exception as exc:
                self.metrics.errors.report("mission_query", exc)

    def _on_mission_reply(self, reply: Any) -> None:  # a Zenoh callback: only enqueue
        if reply.ok is None:
            return
        try:
            self.inbox.put(Received(keys.MISSION, str(reply.ok.key_expr), reply.ok.payload.to_bytes(),
                                    time.time_ns()))
        except queue.Full:
            self.metrics.rejected.reject("overflow", keys.MISSION)

    def _join(self, vehicle_id: str, mission: tod_pb2.Mission) -> None:
        origin, x, y, heading = start_pose(mission.geojson)
        config, plant = self.wanted[vehicle_id]
        draw = draw_vehicle(config, plant, plant_seed(self.settings.seed, vehicle_id))
        publisher = declare_telemetry_publisher(self.egress, keys.vehicle_key(vehicle_id, self._tlm_stream))
        token = self.egress.liveliness().declare_token(keys.alive_key(vehicle_id))
        self.index[vehicle_id] = self.loop.join(vehicle_id, config, origin, x, y, heading, draw)
        self.outlets.append(Outlet(publisher, token))
        self.metrics.vehicles.set(len(self.slots))
        log.info("vehicle %s (%s, plant %s, payload %.0f %%) joined at x=%.1f y=%.1f heading=%.0f deg",
                 vehicle_id, config, plant, 100.0 * draw.payload_frac, x, y, math.degrees(heading))

    # -- input --------------------------------------------------------------------------------------
    def _handle(self, item: Received) -> None:
        stream = item.stream
        vid = keys.parse_vehicle_key(item.key, stream)
        if vid is None:
            self.metrics.rejected.reject("bad_vehicle_id", item.key[:80])
            return
        try:
            if stream == keys.MISSION:
                mission = codec.decode(tod_pb2.Mission, item.payload, key_vehicle=vid)
                try:
                    self.auth.check(mission, keys.MISSION)
                except AuthError:
                    return
                if vid in self.wanted and vid not in self.index:
                    try:
                        self._join(vid, mission)
                    except (ValueError, KeyError, TypeError, IndexError) as exc:
                        self.metrics.rejected.reject("malformed", f"mission: {exc}")
                return
            cmd = codec.decode(tod_pb2.ControlCommand, item.payload, key_vehicle=vid)
        except codec.BadMessage as exc:
            self.metrics.rejected.reject(exc.reason, exc.detail)
            self.metrics.commands.labels(result="rejected").inc()
            return
        i = self.index.get(vid)
        try:
            self.auth.check(cmd, keys.CMD_VEHICLE)
        except AuthError:
            self.metrics.commands.labels(result="rejected_auth").inc()
            if i is not None:
                self.loop.command_rejected(i)  # not executed: as if it was lost
            return
        if i is None:
            self.metrics.commands.labels(result="unknown_vehicle").inc()
            return
        accepted = self.loop.command(i, cmd)
        self.metrics.commands.labels(result="accepted" if accepted else "stale").inc()

    def drain(self) -> None:
        while (item := self.inbox.get(timeout=0.0)) is not None:
            try:
                self._handle(item)
            except Exception as exc:  # one bad message must not stop the fleet
                self.metrics.errors.report(item.stream, exc, item.key[:80])

    # -- the tick -----------------------------------------------------------------------------------
    def controls(self) -> Controls:
        """What each vehicle executes on the next tick (its last command, or the failsafe)."""
        u = self.loop.controls()
        self.metrics.failsafe.set(self.loop.failsafe_count)
        return u

    def tick(self) -> None:
        self.drain()
        if not self.slots:
            return
        t0 = time.perf_counter()
        messages = self.loop.tick(self.controls())
        signer = self.signer
        for outlet, msg in zip(self.outlets, messages, strict=True):
            outlet.publisher.put(msg.SerializeToString() if signer is None else signer.payload(msg, self._tlm_stream))
            self.metrics.telemetry.inc()
        self.metrics.step_seconds.observe(time.perf_counter() - t0)

    def run(self, stop: threading.Event) -> None:
        self.declare()
        try:
            self._loop(stop)
        finally:
            self.close()

    def _loop(self, stop: threading.Event) -> None:
        deadline = time.monotonic() + self.settings.mission_wait_s
        next_query = 0.0
        pacer = Pacer(SIM_DT / self.settings.time_scale)
        while not stop.is_set():
            if len(self.index) < len(self.wanted) and time.monotonic() >= next_query:
                if time.monotonic() > deadline:
                    missing = sorted(set(self.wanted) - set(self.index))
                    log.warning("no mission yet for %s; still waiting", ", ".join(missing))
                    deadline = time.monotonic() + self.settings.mission_wait_s
                self.request_missions()
                next_query = time.monotonic() + 0.5
            self.metrics.loop_lag.observe(pacer.wait())
            try:
                self.tick()
            except Exception as exc:  # a failing step is counted; the next tick tries again
                self.metrics.errors.report("tick", exc)

    def close(self) -> None:
        """Undeclare the liveliness tokens (vehicles leave ``tod/*/alive``), publishers and subscribers."""
        for o in self.outlets:
            for decl in (o.token, o.publisher):
                if decl is not None:
                    with contextlib.suppress(Exception):  # best effort: the session may be closed
                        decl.undeclare()
            o.token = None
        for sub in self._subs:
            with contextlib.suppress(Exception):
                sub.undeclare()
        self._subs.clear()
