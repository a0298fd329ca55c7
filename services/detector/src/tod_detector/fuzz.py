"""``tod bench fuzz``: hostile and extreme input through the detector's real decode + core path.

A small fleet drives generated grid missions at 10 Hz (kinematic, with rounded
corners: operator commands, and telemetry whose echo, steering, yaw rate, wheel
and motor speeds follow them; now and then a vehicle suffers an FDI so real
alerts fire). Every message is then, by a seeded draw, delivered as is or
mutated: bit flips, truncation, extreme values (finite and not, at and past the
codec's bounds), a message of another type on the key, hostile or fresh vehicle
ids, a wrong schema version, oversized payloads, random bytes, and mutated
missions (wrong types, deleted keys, deep nesting, huge numbers). Each one goes
through exactly what the service does with a sample: key parsing,
``codec.decode``, then ``DetectorCore.on_*`` (with the shipped residual
calibration and the shipped ONNX turn models), the 10 Hz ``flush_physics`` and
the sweep, on a synthetic clock. ``on_error`` counts internal errors (the target
is 0); rejections are counted by reason; alerts by kind.

Deterministic by seed (the same seed gives the same figures, except the rate).
"""

from __future__ import annotations

import argparse
import json
import math
import random
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

from google.protobuf.descriptor import FieldDescriptor
from google.protobuf.message import Message

from tod_common.geo import DEFAULT_ORIGIN, GeoOrigin, wrap_angle
from tod_detector import events
from tod_detector.core import CoreConfig, DetectorCore, TooManyVehicles
from tod_detector.physics_stage import TurnSignatureStage, shipped_stage
from tod_detector.reference import Reference, parse_reference
from tod_detector.residual import ResidualCalibration
from tod_detector.vehicle_spec import SPECS
from tod_proto import codec, keys, tod_pb2

SIM_DT = 0.1
CONFIG_ENUM = {"ev1": tod_pb2.DRIVETRAIN_CONFIG_EV1, "ev2": tod_pb2.DRIVETRAIN_CONFIG_EV2,
               "ev4": tod_pb2.DRIVETRAIN_CONFIG_EV4}
MOTORS = {"ev1": (tod_pb2.MOTOR_POSITION_REAR,),
          "ev2": (tod_pb2.MOTOR_POSITION_FRONT, tod_pb2.MOTOR_POSITION_REAR),
          "ev4": (tod_pb2.MOTOR_POSITION_FRONT_LEFT, tod_pb2.MOTOR_POSITION_FRONT_RIGHT,
                  tod_pb2.MOTOR_POSITION_REAR_LEFT, tod_pb2.MOTOR_POSITION_REAR_RIGHT)}
STREAMS: dict[str, type[Message]] = {keys.CMD_OPERATOR: tod_pb2.ControlCommand, keys.TELEMETRY: tod_pb2.Telemetry,
                                     keys.MISSION: tod_pb2.Mission, keys.CONTEXT: tod_pb2.ContextEvent}
#: What the shell hands the core for a decoded message of each stream (:mod:`tod_detector.events`; a mission's text).
EVENT_OF: dict[str, Callable[[Any], Any]] = {keys.CMD_OPERATOR: events.command, keys.TELEMETRY: events.telemetry,
                                            keys.MISSION: lambda m: m.geojson, keys.CONTEXT: events.context}
EXTREME_FLOATS = (0.0, -0.0, 5e-324, 1e-300, 1e200, -1e200, 1.7976931348623157e308, -1.7976931348623157e308,
                  math.inf, -math.inf, math.nan, 1e9, 1e12, -1e12, 720.0, 720.5, 100.0, 100.5, 50.0, 2000.0)
EXTREME_INTS = (0, 1, 2**31 - 1, 2**32, 2**53 + 1, 2**63 - 1, 2**64 - 1, codec.T_WALL_NS_MAX,
                codec.T_WALL_NS_MAX + 1)
HOSTILE_IDS = ("", "x" * 65, "../etc", "a/b", "*", "$x", "van 1", "vän", "a\x00b", "tod/**")
BLOCK_M = 120.0
CORNER_R = 12.0


# -- a generated mission and a vehicle driving it ------------------------------------------------------
def grid_mission(rng: random.Random, mission_id: str, t0: float = 0.0, turns: int = 6,
                 origin: GeoOrigin = DEFAULT_ORIGIN, speed_mps: float = 8.0) -> str:
    """A mission GeoJSON (the contract of proto/README.md) on a 120 m grid: ``turns`` intersections."""
    x, y, h = 0.0, 0.0, 0.0
    pts = [(x, y)]
    its: list[dict[str, Any]] = []
    t = t0
    for k in range(1, turns + 1):
        x, y = x + BLOCK_M * math.cos(h), y + BLOCK_M * math.sin(h)
        pts.append((round(x, 6), round(y, 6)))
        t += BLOCK_M / speed_mps
        man = rng.choice(("st", "lt", "rt"))
        its.append({"id": f"I{k:02d}", "route_index": k, "maneuver": man, "eta_s": round(t, 1), "window_s": 30.0,
                    "xy": (x, y)})
        h += {"st": 0.0, "lt": math.pi / 2, "rt": -math.pi / 2}[man]
    pts.append((x + BLOCK_M * math.cos(h), y + BLOCK_M * math.sin(h)))
    feats: list[dict[str, Any]] = [{
        "type": "Feature", "geometry": {"type": "LineString",
                                        "coordinates": [list(origin.to_lonlat(px, py)) for px, py in pts]},
        "properties": {"mission_id": mission_id, "origin": {"lon": origin.lon, "lat": origin.lat}}}]
    for it in its:
        xy = it.pop("xy")
        feats.append({"type": "Feature", "geometry": {"type": "Point", "coordinates": list(origin.to_lonlat(*xy))},
                      "properties": {"kind": "intersection", **it}})
    return json.dumps({"type": "FeatureCollection", "properties": {"mission_id": mission_id}, "features": feats})


def _dense_path(route_xy: list[tuple[float, float]], step_m: float = 0.5
                ) -> list[tuple[float, float, float, float]]:
    """(x, y, heading, curvature) every ``step_m`` along the route, corners rounded with radius CORNER_R."""
    out: list[tuple[float, float, float, float]] = []
    n = len(route_xy)
    for i in range(n - 1):
        (x0, y0), (x1, y1) = route_xy[i], route_xy[i + 1]
        h = math.atan2(y1 - y0, x1 - x0)
        length = math.hypot(x1 - x0, y1 - y0)
        start = CORNER_R if i > 0 and _turn(route_xy, i) != 0.0 else 0.0
        end = length - (CORNER_R if i + 1 < n - 1 and _turn(route_xy, i + 1) != 0.0 else 0.0)
        s = start
        while s < end:
            out.append((x0 + s * math.cos(h), y0 + s * math.sin(h), h, 0.0))
            s += step_m
        if i + 1 < n - 1 and (dpsi := _turn(route_xy, i + 1)) != 0.0:
            ex, ey = x0 + end * math.cos(h), y0 + end * math.sin(h)
            side = 1.0 if dpsi > 0 else -1.0
            cx, cy = ex - side * CORNER_R * math.sin(h), ey + side * CORNER_R * math.cos(h)
            k = max(1, round(abs(dpsi) * CORNER_R / step_m))
            for j in range(k):
                a = h + dpsi * j / k
                out.append((cx + side * CORNER_R * math.sin(a), cy - side * CORNER_R * math.cos(a), a,
                            side / CORNER_R))
    return out


def _turn(route_xy: list[tuple[float, float]], i: int) -> float:
    (xa, ya), (xb, yb), (xc, yc) = route_xy[i - 1], route_xy[i], route_xy[i + 1]
    return math.remainder(math.atan2(yc - yb, xc - xb) - math.atan2(yb - ya, xb - xa), 2 * math.pi)


@dataclass
class Drive:
    """One vehicle driving a reference at constant speed: consecutive (command, telemetry) pairs, 10 Hz."""

    vid: str
    ref: Reference
    config: str = "ev4"
    speed_mps: float = 8.0
    t: float = 0.0
    wall_ns: int = 1_700_000_000_000_000_000
    cmd_seq: int = 0
    tlm_seq: int = 0
    fdi_deg: float = 0.0  # an attack on the delivered command: the echo and the physics follow it
    stealth: bool = False  # the echo shows the operator's value (only physics reveals the FDI)
    mission_text: str = ""  # the GeoJSON of ``ref`` as published
    announced: bool = False  # the mission was published
    _path: list[tuple[float, float, float, float]] = field(default_factory=list)
    _s: float = 0.0

    def __post_init__(self) -> None:
        self._path = _dense_path([(float(x), float(y)) for x, y in self.ref.route_xy])

    @property
    def done(self) -> bool:
        return self._s >= 0.5 * (len(self._path) - 1)

    def step(self) -> tuple[tod_pb2.ControlCommand, tod_pb2.Telemetry]:
        spec = SPECS[self.config]
        i = min(len(self._path) - 1, int(self._s / 0.5))
        x, y, h, kappa = self._path[i] if self._path else (0.0, 0.0, 0.0, 0.0)
        v = self.speed_mps
        sw = math.degrees(math.atan(spec.wheelbase_m * kappa)) * spec.steering_ratio
        cmd = tod_pb2.ControlCommand(header=codec.header(self.vid, self.cmd_seq, self.t, self.wall_ns),
                                     steering_wheel_deg=round(sw, 3), accelerator_pct=22.0, brake_pct=0.0)
        executed = max(-540.0, min(540.0, sw + self.fdi_deg))
        kappa_exec = math.tan(math.radians(executed / spec.steering_ratio)) / spec.wheelbase_m
        yaw = v * kappa_exec
        lon, lat = self.ref.origin.to_lonlat(x, y)
        omega = v / spec.wheel_radius_m
        dw = yaw * spec.track_m / 2.0 / spec.wheel_radius_m
        tlm = tod_pb2.Telemetry(
            header=codec.header(self.vid, self.tlm_seq, self.t, self.wall_ns + 5_000_000),
            config=CONFIG_ENUM[self.config], battery_soc=0.8, battery_voltage_v=395.0, battery_current_a=25.0,
            velocity_mps=v, ax_mps2=0.0, ay_mps2=v * yaw, az_mps2=9.81, yaw_rate_radps=yaw, roll_rad=0.0,
            pitch_rad=0.0, heading_rad=wrap_angle(h), steering_wheel_deg=executed, accelerator_pct=22.0,
            brake_pct=0.0, wheel_speed_radps=[omega - dw, omega + dw, omega - dw, omega + dw], latitude_deg=lat,
            longitude_deg=lon, health=tod_pb2.HEALTH_STATUS_OK, commands_received=self.cmd_seq + 1,
            echo=tod_pb2.CommandEcho(seq=self.cmd_seq, steering_wheel_deg=sw if self.stealth else executed,
                                     accelerator_pct=22.0))
        rpm = omega * (1.0 if self.config == "ev4" else 10.0) * 60.0 / (2 * math.pi)  # hub motors: no gear
        for pos in MOTORS[self.config]:
            tlm.motors.add(position=pos, speed_rpm=rpm, torque_nm=40.0, power_w=40.0 * rpm * 2 * math.pi / 60.0)
        self.cmd_seq += 1
        self.tlm_seq += 1
        self.t = round(self.t + SIM_DT, 3)
        self.wall_ns += 100_000_000
        self._s += v * SIM_DT
        return cmd, tlm


# -- mutations --------------------------------------------------------------------------------------
def _numeric_fields(msg: Message) -> list[tuple[Message, Any]]:
    out: list[tuple[Message, Any]] = []
    for f in msg.DESCRIPTOR.fields:
        if f.type == f.TYPE_MESSAGE:
            if f.is_repeated:
                for child in getattr(msg, f.name):
                    out += _numeric_fields(child)
            elif msg.HasField(f.name):
                out += _numeric_fields(getattr(msg, f.name))
        elif f.type not in (f.TYPE_STRING, f.TYPE_BYTES, f.TYPE_BOOL):
            out.append((msg, f))
    return out


_WIRE_INTS = {FieldDescriptor.TYPE_INT64: (-(2**63), 2**63 - 1), FieldDescriptor.TYPE_SINT64: (-(2**63), 2**63 - 1),
              FieldDescriptor.TYPE_SFIXED64: (-(2**63), 2**63 - 1), FieldDescriptor.TYPE_UINT64: (0, 2**64 - 1),
              FieldDescriptor.TYPE_FIXED64: (0, 2**64 - 1), FieldDescriptor.TYPE_UINT32: (0, 2**32 - 1),
              FieldDescriptor.TYPE_FIXED32: (0, 2**32 - 1)}
_INT32 = (-(2**31), 2**31 - 1)


def _set_extreme(rng: random.Random, msg: Message, at_bounds: bool) -> None:
    """One numeric field to an extreme value, or (``at_bounds``) ranged fields to one of their bounds."""
    fields = _numeric_fields(msg)
    if not fields:
        return
    if at_bounds:
        for owner, f in fields:
            lo_hi = codec.RANGES.get(owner.DESCRIPTOR.name, {}).get(f.name)
            if lo_hi is not None and rng.random() < 0.5:
                _assign(owner, f, rng.choice(lo_hi))
        return
    owner, f = rng.choice(fields)
    if f.type in (f.TYPE_DOUBLE, f.TYPE_FLOAT):
        _assign(owner, f, rng.choice(EXTREME_FLOATS))
        return
    lo, hi = _WIRE_INTS.get(f.type, _INT32)
    value = rng.choice(EXTREME_INTS) * rng.choice((1, 1, -1))
    _assign(owner, f, min(hi, max(lo, value)))


def _assign(owner: Message, f: Any, value: Any) -> None:
    if f.is_repeated:
        seq = getattr(owner, f.name)
        if len(seq):
            seq[0] = value
        else:
            seq.append(value)
    else:
        setattr(owner, f.name, value)


def mutate_mission(rng: random.Random, text: str) -> str:
    """A hostile variant of a mission's GeoJSON text."""
    doc = json.loads(text)
    r = rng.random()
    feats = doc["features"]
    if r < 0.15:
        return text[: rng.randrange(len(text))]
    if r < 0.25:
        depth = rng.choice((40, 1000, 5000))
        return "[" * depth + "]" * depth
    if r < 0.35:
        doc["features"] = feats * rng.choice((2, 50))  # duplicates: two route LineStrings
    elif r < 0.5:
        f = rng.choice(feats)
        key = rng.choice(list(f["properties"]) or ["x"])
        f["properties"][key] = rng.choice((None, [], {}, "lt", -1, 1e308, 10**40, True, "x" * 2000,
                                           {"a": [1, [2, [3]]]}))
    elif r < 0.6:
        rng.choice(feats).pop(rng.choice(("geometry", "properties", "type")), None)
    elif r < 0.7:
        f = rng.choice(feats)
        f["geometry"] = rng.choice((None, [], "Point", {"type": "Point", "coordinates": [1e308, -1e308]},
                                    {"type": "LineString", "coordinates": [[0, 0]]}))
    elif r < 0.8:
        route = feats[0]["geometry"]["coordinates"]
        i = rng.randrange(len(route))
        route[i] = rng.choice(([200.0, 95.0], [math.nan, 0.0], ["a", "b"], [0.0], [1e-300, -1e-300]))
    elif r < 0.9:
        feats[0]["properties"]["origin"] = rng.choice(({"lon": 11.0, "lat": 89.9}, {"lon": "x"}, [], {"lat": 1e300}))
    else:
        route = feats[0]["geometry"]["coordinates"]
        feats[0]["geometry"]["coordinates"] = route * rng.choice((10, 900))  # long, within the contract
    return json.dumps(doc, allow_nan=True)


# -- the run ----------------------------------------------------------------------------------------
@dataclass
class FuzzReport:
    messages: int = 0
    seconds: float = 0.0
    accepted: Counter[str] = field(default_factory=Counter)  # by stream
    rejected: Counter[str] = field(default_factory=Counter)  # by reason
    internal_errors: Counter[str] = field(default_factory=Counter)  # by where
    alerts: Counter[str] = field(default_factory=Counter)  # by kind/status
    mutations: Counter[str] = field(default_factory=Counter)
    numeric_resets: int = 0
    lockouts: int = 0  # fleet vehicles refused as too_many_vehicles (the target is 0)

    @property
    def rate(self) -> float:
        return self.messages / self.seconds if self.seconds > 0 else 0.0

    def to_json(self) -> dict[str, Any]:
        return {"messages": self.messages, "seconds": round(self.seconds, 3), "messages_per_s": round(self.rate, 1),
                "accepted": dict(sorted(self.accepted.items())), "rejected": dict(sorted(self.rejected.items())),
                "internal_errors": sum(self.internal_errors.values()),
                "internal_errors_by_where": dict(sorted(self.internal_errors.items())),
                "alerts": sum(self.alerts.values()), "alerts_by_kind": dict(sorted(self.alerts.items())),
                "mutations": dict(sorted(self.mutations.items())), "numeric_resets": self.numeric_resets,
                "fleet_lockouts": self.lockouts}


MUTATIONS: tuple[tuple[str, float], ...] = (
    ("valid", 0.40), ("bit_flip", 0.08), ("truncate", 0.05), ("extreme_value", 0.12), ("at_bounds", 0.06),
    ("wrong_type", 0.05), ("hostile_id", 0.04), ("fresh_id", 0.04), ("key_mismatch", 0.02),
    ("schema_version", 0.02), ("oversized", 0.02), ("random_bytes", 0.05), ("reorder", 0.05),
)


class Fuzzer:
    """Generates the fuzzed samples of a seed and drives them through decode + core."""

    def __init__(self, seed: int = 0, vehicles: int = 8, turn_stage: TurnSignatureStage | None = None,
                 residual: ResidualCalibration | None = None, config: CoreConfig | None = None) -> None:
        self.rng = random.Random(seed)
        self.report = FuzzReport()
        self.core = DetectorCore(config or CoreConfig(max_vehicles=2 * vehicles, idle_ttl_s=30.0, stale_after_s=2.0),
                                 turn_stage=turn_stage, residual=residual, on_error=self._on_error)
        self.now = 0.0
        self._dt = SIM_DT / (2 * vehicles)  # the fleet's two 10 Hz streams set the synthetic clock
        self._next_flush = SIM_DT
        self._next_sweep = 0.5
        self.fleet = [self._new_drive(f"van-{k}", t0=0.0) for k in range(vehicles)]
        self._fleet_ids = {d.vid for d in self.fleet}
        self._missions: dict[str, str] = {}
        self._pending: list[tuple[str, bytes]] = []  # samples held back (reordering)
        self._names = [n for n, _ in MUTATIONS]
        self._weights = [w for _, w in MUTATIONS]
        self._fresh = 0

    def _on_error(self, where: str, exc: BaseException) -> None:
        self.report.internal_errors[where] += 1

    def _new_drive(self, vid: str, t0: float) -> Drive:
        mid = f"{vid}-m{self.rng.randrange(10**6)}"
        text = grid_mission(self.rng, mid, t0=t0, turns=self.rng.randint(3, 8))
        return Drive(vid, parse_reference(text), config=self.rng.choice(("ev1", "ev2", "ev4")),
                     speed_mps=self.rng.uniform(5.0, 11.0), t=t0, mission_text=text)

    # -- sample generation
    def samples(self) -> Iterator[tuple[str, bytes]]:
        """(key, payload) pairs, forever: the fleet's traffic, each sample mutated by the seed."""
        rng = self.rng
        step = 0
        while True:
            for i, d in enumerate(self.fleet):
                if d.done:  # the next mission; the sequence numbers jump (a counted gap)
                    old = d
                    d = self.fleet[i] = self._new_drive(d.vid, t0=d.t)
                    d.wall_ns, d.tlm_seq, d.cmd_seq = old.wall_ns, old.tlm_seq + 3, old.cmd_seq + 3
                if step % 300 == 0 or not d.announced:
                    d.announced = True
                    yield from self._mutated(keys.MISSION, self._mission(d))
                if rng.random() < 0.002:
                    d.fdi_deg = rng.choice((0.0, 0.0, 30.0, -45.0, 120.0))
                    d.stealth = rng.random() < 0.5
                cmd, tlm = d.step()
                yield from self._mutated(keys.CMD_OPERATOR, cmd)
                yield from self._mutated(keys.TELEMETRY, tlm)
                if rng.random() < 0.004:
                    yield from self._mutated(keys.CONTEXT, self._context(d))
            step += 1

    def _mission(self, d: Drive) -> tod_pb2.Mission:
        text = d.mission_text
        if self.rng.random() < 0.3:
            text = mutate_mission(self.rng, text)
        return tod_pb2.Mission(header=codec.header(d.vid, 0, d.t, d.wall_ns), mission_id=d.ref.mission_id,
                               geojson=text)

    def _context(self, d: Drive) -> tod_pb2.ContextEvent:
        rng = self.rng
        it = rng.choice(d.ref.intersections) if d.ref.intersections else None
        return tod_pb2.ContextEvent(
            header=codec.header(d.vid, rng.randrange(1000), d.t, d.wall_ns), event_id=f"ev-{rng.randrange(50)}",
            kind=cast(Any, rng.choice((0, 1, 2, 3, 4, 17))), intersection_id=it.id if it else "",
            latitude_deg=it.lat if it else 0.0, longitude_deg=it.lon if it else 0.0,
            radius_m=rng.choice((0.0, 30.0, 50_000.0)), t_start=d.t, t_end=rng.choice((0.0, d.t + 20.0, 1e9)),
            active=rng.random() < 0.8, description="roadworks" * rng.randint(0, 30))

    def _mutated(self, stream: str, msg: Message) -> Iterator[tuple[str, bytes]]:
        rng = self.rng
        kind = rng.choices(self._names, self._weights)[0]
        self.report.mutations[kind] += 1
        vid = msg.header.vehicle_id  # type: ignore[attr-defined]
        key = keys.vehicle_key(vid, stream)
        if kind == "extreme_value" or kind == "at_bounds":
            _set_extreme(rng, msg, at_bounds=kind == "at_bounds")
        elif kind == "schema_version":
            msg.header.schema_version = rng.choice((0, 2, 2**32 - 1))  # type: ignore[attr-defined]
        elif kind == "key_mismatch":
            key = keys.vehicle_key("van-x" + vid, stream)
        elif kind == "hostile_id":
            bad = rng.choice(HOSTILE_IDS)
            if rng.random() < 0.5:
                key = f"tod/{bad}/{stream}"
            else:
                msg.header.vehicle_id = bad  # type: ignore[attr-defined]
        elif kind == "fresh_id":  # a valid id never seen before (one-message vehicles, cap pressure)
            self._fresh += 1
            fresh = f"g{self._fresh}-{rng.randrange(10**9)}"
            msg.header.vehicle_id = fresh  # type: ignore[attr-defined]
            key = keys.vehicle_key(fresh, stream)
        payload = msg.SerializeToString()
        if kind == "bit_flip":
            b = bytearray(payload)
            for _ in range(rng.randint(1, 8)):
                if b:
                    b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
            payload = bytes(b)
        elif kind == "truncate":
            payload = payload[: rng.randrange(len(payload) + 1)]
        elif kind == "wrong_type":
            key = keys.vehicle_key(vid, rng.choice([s for s in STREAMS if s != stream]))
        elif kind == "oversized":  # an unknown length-delimited field (number 18) past the size limit
            size = codec.MAX_MISSION_BYTES if stream == keys.MISSION else codec.MAX_PAYLOAD_BYTES
            payload += b"\x92\x01" + _varint(size) + b"x" * size
        elif kind == "random_bytes":
            payload = rng.randbytes(rng.randint(0, 200))
        if kind == "reorder":
            self._pending.append((key, payload))
            return
        yield key, payload
        if self._pending and rng.random() < 0.5:
            yield self._pending.pop(rng.randrange(len(self._pending)))

    # -- the detector's path
    def feed(self, key: str, payload: bytes) -> None:
        """One sample exactly as the service handles it: key, decode, core (and the 10 Hz/2 Hz ticks)."""
        r = self.report
        r.messages += 1
        stream = next(s for s in STREAMS if key.endswith("/" + s))
        vid = keys.parse_vehicle_key(key, stream)
        if vid is None:
            r.rejected["bad_vehicle_id"] += 1
        else:
            try:
                msg = codec.decode(STREAMS[stream], payload, key_vehicle=vid)
            except codec.BadMessage as exc:
                r.rejected[exc.reason] += 1
            except Exception:
                r.internal_errors["decode"] += 1
            else:
                self._dispatch(stream, vid, msg)
        self.now += self._dt
        if self.now >= self._next_flush:
            self._next_flush = self.now + SIM_DT
            self._alerts(self._call(self.core.flush_physics))
        if self.now >= self._next_sweep:
            self._next_sweep = self.now + 0.5
            out = self._call(self.core.sweep, self.now)
            if out is not None:
                self._alerts(out[0])

    def _dispatch(self, stream: str, vid: str, msg: Any) -> None:
        r = self.report
        core = self.core
        handlers: dict[str, Callable[[str, Any, float], list[Any]]] = {
            keys.CMD_OPERATOR: core.on_command, keys.TELEMETRY: core.on_telemetry,
            keys.MISSION: core.on_mission, keys.CONTEXT: core.on_context}
        handler = handlers[stream]
        try:
            new = handler(vid, EVENT_OF[stream](msg), self.now)  # the shell's hand-over: events, a mission's text
        except TooManyVehicles:
            r.rejected["too_many_vehicles"] += 1
            if vid in self._fleet_ids:
                r.lockouts += 1
            return
        except ValueError:
            if stream != keys.MISSION:
                raise
            r.rejected["malformed"] += 1
            return
        except Exception:  # what the core must never do: counted, the run goes on
            r.internal_errors["escaped"] += 1
            return
        r.accepted[stream] += 1
        self._alerts(new)

    def _call(self, fn: Callable[..., Any], *args: Any) -> Any:
        try:
            return fn(*args)
        except Exception:
            self.report.internal_errors["escaped"] += 1
            return None

    def _alerts(self, alerts: list[Any] | None) -> None:
        for a in alerts or ():
            self.report.alerts[f"{a.kind}/{a.status}"] += 1

    def run(self, n: int, progress: Callable[[int], None] | None = None) -> FuzzReport:
        t0 = time.perf_counter()
        for k, (key, payload) in enumerate(self.samples()):
            if k >= n:
                break
            self.feed(key, payload)
            if progress is not None and (k + 1) % 1000 == 0:
                progress(1000)
        self.report.seconds = time.perf_counter() - t0
        self.report.numeric_resets = self.core.numeric_resets
        if progress is not None:
            progress(n % 1000)
        return self.report


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b, n = n & 0x7F, n >> 7
        out.append(b | (0x80 if n else 0))
        if not n:
            return bytes(out)


def fuzz(n: int, seed: int = 0, vehicles: int = 8, progress: Callable[[int], None] | None = None) -> FuzzReport:
    """Run ``n`` fuzzed messages through a detector core as the service builds it."""
    f = Fuzzer(seed, vehicles, turn_stage=shipped_stage(), residual=ResidualCalibration.load())
    return f.run(n, progress)


def _print(rep: FuzzReport, out: Any) -> None:
    d = rep.to_json()
    print(f"messages      {rep.messages:>12,}   {rep.rate:,.0f} msg/s ({rep.seconds:.1f} s)", file=out)
    print(f"accepted      {sum(rep.accepted.values()):>12,}   {d['accepted']}", file=out)
    print(f"rejected      {sum(rep.rejected.values()):>12,}", file=out)
    for reason, count in sorted(rep.rejected.items(), key=lambda kv: -kv[1]):
        print(f"  {reason:<22}{count:>12,}", file=out)
    print(f"internal errors {d['internal_errors']:>10,}   {d['internal_errors_by_where'] or ''}", file=out)
    print(f"alerts        {d['alerts']:>12,}", file=out)
    for kind, count in sorted(rep.alerts.items(), key=lambda kv: -kv[1]):
        print(f"  {kind:<38}{count:>10,}", file=out)
    print(f"fleet vehicles locked out {rep.lockouts:,}   residual numeric resets {rep.numeric_resets:,}", file=out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="tod bench fuzz", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--messages", type=int, default=100_000, help="fuzzed messages to send (default 100000)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--vehicles", type=int, default=8, help="vehicles of the driving fleet (default 8)")
    ap.add_argument("--json", type=Path, help="also write the figures to this JSON file")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    if args.messages < 0 or args.vehicles < 1:
        ap.error("--messages must be >= 0 and --vehicles >= 1")
    if args.no_progress:
        rep = fuzz(args.messages, args.seed, args.vehicles)
    else:
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

        with Progress("fuzz", BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(), transient=True) as bar:
            task = bar.add_task("fuzz", total=args.messages)
            rep = fuzz(args.messages, args.seed, args.vehicles, progress=lambda k: bar.advance(task, k))
    _print(rep, sys.stdout)
    if args.json:
        args.json.write_text(json.dumps({"seed": args.seed, **rep.to_json()}, indent=2) + "\n", encoding="utf-8")
    return 1 if rep.internal_errors else 0


if __name__ == "__main__":
    raise SystemExit(main())
