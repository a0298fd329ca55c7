"""Adapter: stored alerts to the ``Alert`` wire message."""

from __future__ import annotations

import json
from collections import OrderedDict

from tod_detector.model import Alert, AlertStatus, Severity
from tod_proto import codec, tod_pb2

STATUS = {AlertStatus.FIRING: tod_pb2.ALERT_STATUS_FIRING, AlertStatus.SUPPRESSED: tod_pb2.ALERT_STATUS_SUPPRESSED,
          AlertStatus.RESOLVED: tod_pb2.ALERT_STATUS_RESOLVED}
SEVERITY = {Severity.INFO: tod_pb2.SEVERITY_INFO, Severity.WARNING: tod_pb2.SEVERITY_WARNING,
            Severity.CRITICAL: tod_pb2.SEVERITY_CRITICAL}


class AlertSeqs:
    """``header.seq`` of each vehicle's alert stream ``tod/<v>/alerts``: 0, 1, 2, ... per vehicle, no gaps.

    Bounded: the counters of the ``capacity`` vehicles that raised an alert most
    recently are kept (a few times the vehicle limit, a few bytes each), so a
    vehicle whose live state was evicted (idle) and that comes back *continues*
    its stream where it stopped, and subscribers see no reset. Only a vehicle
    silent while ``capacity`` others raised alerts, or a detector restart,
    starts again at 0 (like every stream of the stack after a restart).
    """

    def __init__(self, capacity: int) -> None:
        if capacity < 1:
            raise ValueError("capacity must be >= 1")
        self._capacity = capacity
        self._next: OrderedDict[str, int] = OrderedDict()

    def next(self, vehicle_id: str) -> int:
        seq = self._next.pop(vehicle_id, 0)
        self._next[vehicle_id] = seq + 1
        if len(self._next) > self._capacity:
            self._next.popitem(last=False)
        return seq

    def __len__(self) -> int:
        return len(self._next)


def to_proto(a: Alert, seq: int) -> tod_pb2.Alert:
    return tod_pb2.Alert(
        header=codec.header(a.vehicle_id, seq, a.starts_at_sim),
        id=a.id, fingerprint=a.fingerprint, kind=str(a.kind), severity=SEVERITY[a.severity], status=STATUS[a.status],
        starts_at_sim=a.starts_at_sim, ends_at_sim=a.ends_at_sim or 0.0,
        starts_at_wall_ns=int(a.starts_at.timestamp() * 1e9),
        ends_at_wall_ns=int(a.ends_at.timestamp() * 1e9) if a.ends_at else 0,
        latitude_deg=a.location.lat if a.location else 0.0, longitude_deg=a.location.lon if a.location else 0.0,
        intersection_id=a.intersection_id or "", expected=a.expected or "", observed=a.observed or "",
        summary=a.summary, evidence_json=json.dumps(a.evidence, default=str),
        suppressed_reason=a.suppressed_reason or "",
    )
