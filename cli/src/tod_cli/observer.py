"""The launcher's view of the wire: what every stream carried, per vehicle.

Subscribes (through the launcher's own Zenoh session) to the streams of every
vehicle, checks sequence numbers, and keeps the delivered trajectory so that the
summary can say what each vehicle actually did at each intersection. Samples are
handed from Zenoh callbacks to a worker thread through an :class:`Inbox`.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Any

from tod_common.maneuver import Pose
from tod_common.seq import SeqTracker
from tod_common.zenoh_io import Inbox, Received
from tod_operator_sim.mission import Mission
from tod_proto import codec, keys, tod_pb2

#: Distinct alerts of the fleet vans kept for the live table's count.
MAX_FLEET_ALERTS = 100_000
STREAMS = (keys.TELEMETRY, keys.TELEMETRY_RAW, keys.CMD_OPERATOR, keys.CMD_VEHICLE, keys.ALERTS)


@dataclass
class StreamStats:
    seq: SeqTracker = field(default_factory=SeqTracker)
    t_first: float | None = None
    t_last: float | None = None

    def observe(self, seq: int, t_sim: float) -> None:
        self.seq.observe(seq)
        if self.t_first is None:
            self.t_first = t_sim
        self.t_last = t_sim

    def rate_hz(self) -> float | None:
        if self.t_first is None or self.t_last is None or self.t_last <= self.t_first:
            return None
        return (self.seq.received - 1) / (self.t_last - self.t_first)

    def as_dict(self) -> dict[str, Any]:
        rate = self.rate_hz()
        return {
            "received": self.seq.received,
            "gaps": self.seq.gaps,
            "missing": self.seq.missing,
            "out_of_order": self.seq.out_of_order,
            "rate_hz_sim": None if rate is None else round(rate, 3),
        }


@dataclass
class VehicleView:
    vehicle_id: str
    mission: Mission | None = None
    streams: dict[str, StreamStats] = field(default_factory=lambda: {s: StreamStats() for s in STREAMS})
    poses: list[Pose] = field(default_factory=list)
    last: tod_pb2.Telemetry | None = None
    last_raw: tod_pb2.Telemetry | None = None
    #: The latest version of each distinct alert, by alert id, in order of first appearance. The detector
    #: publishes an alert again on every update (a repeat, a status change), so counting the messages
    #: counts updates, not alerts (the REST summary counts alerts).
    alerts: dict[str, tod_pb2.Alert] = field(default_factory=dict)
    alert_updates: int = 0

    def on_alert(self, alert: tod_pb2.Alert) -> None:
        """Keep the newest version of ``alert`` (by its header seq: an older update arriving late is ignored)."""
        self.alert_updates += 1
        old = self.alerts.get(alert.id)
        if old is None or alert.header.seq >= old.header.seq:
            self.alerts[alert.id] = alert

    def alert_counts(self) -> tuple[int, int]:
        """(firing, total) over the distinct alerts of this vehicle."""
        firing = sum(a.status == tod_pb2.ALERT_STATUS_FIRING for a in self.alerts.values())
        return firing, len(self.alerts)


class Observer:
    def __init__(self, session: Any, missions: dict[str, Mission]) -> None:
        self.session = session
        self.inbox = Inbox(maxsize=100_000, on_overflow=self._overflow)
        self.vehicles = {vid: VehicleView(vid, m) for vid, m in missions.items()}
        self.rejected = 0
        self.overflow = 0
        #: The alerts of the vehicles not followed (``tod demo --fleet``: the fleet vans), newest version by id.
        self.fleet_alerts: dict[str, tod_pb2.Alert] = {}
        self.lock = threading.Lock()
        self._subs: list[Any] = []
        self._stop = threading.Event()
        self._worker = threading.Thread(target=self._run, name="observer", daemon=True)

    def _overflow(self, stream: str) -> None:
        self.overflow += 1

    def start(self) -> None:
        """Subscribe to the streams of the followed vehicles only (a fleet's traffic never reaches the launcher)
        and to every vehicle's alerts."""
        for stream in STREAMS:
            if stream == keys.ALERTS:
                self._subs.append(self.session.declare_subscriber(keys.wildcard(stream), self.inbox.callback(stream)))
                continue
            for vid in self.vehicles:
                self._subs.append(self.session.declare_subscriber(keys.vehicle_key(vid, stream),
                                                                  self.inbox.callback(stream)))
        self._worker.start()

    def fleet_alert_counts(self) -> tuple[int, int]:
        """(firing, total) over the distinct alerts of the vehicles not followed."""
        with self.lock:
            firing = sum(a.status == tod_pb2.ALERT_STATUS_FIRING for a in self.fleet_alerts.values())
            return firing, len(self.fleet_alerts)

    def stop(self) -> None:
        self._stop.set()
        self._worker.join(timeout=5)
        for s in self._subs:
            s.undeclare()

    def _run(self) -> None:
        while not self._stop.is_set() or self.inbox.qsize():
            item = self.inbox.get(timeout=0.1)
            if item is not None:
                self._handle(item)

    def _handle(self, item: Received) -> None:
        vid = keys.parse_vehicle_key(item.key, item.stream)
        view = self.vehicles.get(vid) if vid else None
        if view is None:
            if vid is not None and item.stream == keys.ALERTS:
                self._fleet_alert(vid, item.payload)
            else:
                self.rejected += 1
            return
        cls: type[Any] = {
            keys.TELEMETRY: tod_pb2.Telemetry,
            keys.TELEMETRY_RAW: tod_pb2.Telemetry,
            keys.CMD_OPERATOR: tod_pb2.ControlCommand,
            keys.CMD_VEHICLE: tod_pb2.ControlCommand,
            keys.ALERTS: tod_pb2.Alert,
        }[item.stream]
        try:
            msg = codec.decode(cls, item.payload, key_vehicle=vid)
        except codec.BadMessage:
            self.rejected += 1
            return
        with self.lock:
            view.streams[item.stream].observe(msg.header.seq, msg.header.t_sim)
            if item.stream == keys.TELEMETRY:
                view.last = msg
                if view.mission is not None:
                    x, y = view.mission.origin.to_xy(msg.longitude_deg, msg.latitude_deg)
                    view.poses.append(Pose(msg.header.t_sim, x, y, msg.heading_rad))
            elif item.stream == keys.TELEMETRY_RAW:
                view.last_raw = msg
            elif item.stream == keys.ALERTS:
                view.on_alert(msg)

    def _fleet_alert(self, vid: str, payload: bytes) -> None:
        try:
            alert = codec.decode(tod_pb2.Alert, payload, key_vehicle=vid)
        except codec.BadMessage:
            self.rejected += 1
            return
        with self.lock:
            old = self.fleet_alerts.get(alert.id)
            if old is None or alert.header.seq >= old.header.seq:
                self.fleet_alerts[alert.id] = alert
            while len(self.fleet_alerts) > MAX_FLEET_ALERTS:  # bounded: the oldest first
                self.fleet_alerts.pop(next(iter(self.fleet_alerts)))
