"""PCADS wire contract (schema version 1).

Messages are generated from ``proto/tod/v1/tod.proto`` into :mod:`tod_proto.tod_pb2`;
key expressions live in :mod:`tod_proto.keys`; :mod:`tod_proto.codec` decodes with
validation (size, schema version, vehicle id, finite numbers, ranges); :mod:`tod_proto.limits`
bounds the mission contract.
"""

from tod_proto.tod_pb2 import (
    Alert,
    AlertStatus,
    AttackList,
    AttackRecord,
    AttackSpec,
    AttackStatus,
    AttackTrigger,
    CommandEcho,
    ContextEvent,
    ContextKind,
    ControlCommand,
    DrivetrainConfig,
    GridEdge,
    Header,
    HealthStatus,
    Mission,
    Motor,
    MotorPosition,
    Severity,
    Telemetry,
    WaveformPoint,
)

SCHEMA_VERSION = 1

__all__ = [
    "SCHEMA_VERSION",
    "Alert",
    "AlertStatus",
    "AttackList",
    "AttackRecord",
    "AttackSpec",
    "AttackStatus",
    "AttackTrigger",
    "CommandEcho",
    "ContextEvent",
    "ContextKind",
    "ControlCommand",
    "DrivetrainConfig",
    "GridEdge",
    "Header",
    "HealthStatus",
    "Mission",
    "Motor",
    "MotorPosition",
    "Severity",
    "Telemetry",
    "WaveformPoint",
]
