"""Adapter: stored alerts to the ``Alert`` wire message."""

from __future__ import annotations

import json

from tod_detector.model import Alert, AlertStatus, Severity
from tod_proto import codec, tod_pb2

STATUS = {AlertStatus.FIRING: tod_pb2.ALERT_STATUS_FIRING, AlertStatus.SUPPRESSED: tod_pb2.ALERT_STATUS_SUPPRESSED,
          AlertStatus.RESOLVED: tod_pb2.ALERT_STATUS_RESOLVED}
SEVERITY = {Severity.INFO: tod_pb2.SEVERITY_INFO, Severity.WARNING: tod_pb2.SEVERITY_WARNING,
            Severity.CRITICAL: tod_pb2.SEVERITY_CRITICAL}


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
