from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class DrivetrainConfig(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    DRIVETRAIN_CONFIG_UNSPECIFIED: _ClassVar[DrivetrainConfig]
    DRIVETRAIN_CONFIG_EV1: _ClassVar[DrivetrainConfig]
    DRIVETRAIN_CONFIG_EV2: _ClassVar[DrivetrainConfig]
    DRIVETRAIN_CONFIG_EV4: _ClassVar[DrivetrainConfig]

class MotorPosition(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    MOTOR_POSITION_UNSPECIFIED: _ClassVar[MotorPosition]
    MOTOR_POSITION_FRONT: _ClassVar[MotorPosition]
    MOTOR_POSITION_REAR: _ClassVar[MotorPosition]
    MOTOR_POSITION_FRONT_LEFT: _ClassVar[MotorPosition]
    MOTOR_POSITION_FRONT_RIGHT: _ClassVar[MotorPosition]
    MOTOR_POSITION_REAR_LEFT: _ClassVar[MotorPosition]
    MOTOR_POSITION_REAR_RIGHT: _ClassVar[MotorPosition]

class HealthStatus(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    HEALTH_STATUS_UNSPECIFIED: _ClassVar[HealthStatus]
    HEALTH_STATUS_OK: _ClassVar[HealthStatus]
    HEALTH_STATUS_DEGRADED: _ClassVar[HealthStatus]
    HEALTH_STATUS_FAULT: _ClassVar[HealthStatus]

class ContextKind(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    CONTEXT_KIND_UNSPECIFIED: _ClassVar[ContextKind]
    CONTEXT_KIND_ROAD_CLOSURE: _ClassVar[ContextKind]
    CONTEXT_KIND_DETOUR: _ClassVar[ContextKind]
    CONTEXT_KIND_EMERGENCY_VEHICLE: _ClassVar[ContextKind]
    CONTEXT_KIND_WEATHER: _ClassVar[ContextKind]

class AlertStatus(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    ALERT_STATUS_UNSPECIFIED: _ClassVar[AlertStatus]
    ALERT_STATUS_FIRING: _ClassVar[AlertStatus]
    ALERT_STATUS_SUPPRESSED: _ClassVar[AlertStatus]
    ALERT_STATUS_RESOLVED: _ClassVar[AlertStatus]

class Severity(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    SEVERITY_UNSPECIFIED: _ClassVar[Severity]
    SEVERITY_INFO: _ClassVar[Severity]
    SEVERITY_WARNING: _ClassVar[Severity]
    SEVERITY_CRITICAL: _ClassVar[Severity]
DRIVETRAIN_CONFIG_UNSPECIFIED: DrivetrainConfig
DRIVETRAIN_CONFIG_EV1: DrivetrainConfig
DRIVETRAIN_CONFIG_EV2: DrivetrainConfig
DRIVETRAIN_CONFIG_EV4: DrivetrainConfig
MOTOR_POSITION_UNSPECIFIED: MotorPosition
MOTOR_POSITION_FRONT: MotorPosition
MOTOR_POSITION_REAR: MotorPosition
MOTOR_POSITION_FRONT_LEFT: MotorPosition
MOTOR_POSITION_FRONT_RIGHT: MotorPosition
MOTOR_POSITION_REAR_LEFT: MotorPosition
MOTOR_POSITION_REAR_RIGHT: MotorPosition
HEALTH_STATUS_UNSPECIFIED: HealthStatus
HEALTH_STATUS_OK: HealthStatus
HEALTH_STATUS_DEGRADED: HealthStatus
HEALTH_STATUS_FAULT: HealthStatus
CONTEXT_KIND_UNSPECIFIED: ContextKind
CONTEXT_KIND_ROAD_CLOSURE: ContextKind
CONTEXT_KIND_DETOUR: ContextKind
CONTEXT_KIND_EMERGENCY_VEHICLE: ContextKind
CONTEXT_KIND_WEATHER: ContextKind
ALERT_STATUS_UNSPECIFIED: AlertStatus
ALERT_STATUS_FIRING: AlertStatus
ALERT_STATUS_SUPPRESSED: AlertStatus
ALERT_STATUS_RESOLVED: AlertStatus
SEVERITY_UNSPECIFIED: Severity
SEVERITY_INFO: Severity
SEVERITY_WARNING: Severity
SEVERITY_CRITICAL: Severity

class Header(_message.Message):
    __slots__ = ("schema_version", "vehicle_id", "seq", "t_sim", "t_wall_ns")
    SCHEMA_VERSION_FIELD_NUMBER: _ClassVar[int]
    VEHICLE_ID_FIELD_NUMBER: _ClassVar[int]
    SEQ_FIELD_NUMBER: _ClassVar[int]
    T_SIM_FIELD_NUMBER: _ClassVar[int]
    T_WALL_NS_FIELD_NUMBER: _ClassVar[int]
    schema_version: int
    vehicle_id: str
    seq: int
    t_sim: float
    t_wall_ns: int
    def __init__(self, schema_version: _Optional[int] = ..., vehicle_id: _Optional[str] = ..., seq: _Optional[int] = ..., t_sim: _Optional[float] = ..., t_wall_ns: _Optional[int] = ...) -> None: ...

class Authenticator(_message.Message):
    __slots__ = ("key_id", "alg", "epoch", "tag")
    KEY_ID_FIELD_NUMBER: _ClassVar[int]
    ALG_FIELD_NUMBER: _ClassVar[int]
    EPOCH_FIELD_NUMBER: _ClassVar[int]
    TAG_FIELD_NUMBER: _ClassVar[int]
    key_id: str
    alg: str
    epoch: int
    tag: bytes
    def __init__(self, key_id: _Optional[str] = ..., alg: _Optional[str] = ..., epoch: _Optional[int] = ..., tag: _Optional[bytes] = ...) -> None: ...

class ControlCommand(_message.Message):
    __slots__ = ("header", "steering_wheel_deg", "accelerator_pct", "brake_pct", "auth")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    STEERING_WHEEL_DEG_FIELD_NUMBER: _ClassVar[int]
    ACCELERATOR_PCT_FIELD_NUMBER: _ClassVar[int]
    BRAKE_PCT_FIELD_NUMBER: _ClassVar[int]
    AUTH_FIELD_NUMBER: _ClassVar[int]
    header: Header
    steering_wheel_deg: float
    accelerator_pct: float
    brake_pct: float
    auth: Authenticator
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., steering_wheel_deg: _Optional[float] = ..., accelerator_pct: _Optional[float] = ..., brake_pct: _Optional[float] = ..., auth: _Optional[_Union[Authenticator, _Mapping]] = ...) -> None: ...

class Motor(_message.Message):
    __slots__ = ("position", "speed_rpm", "torque_nm", "power_w")
    POSITION_FIELD_NUMBER: _ClassVar[int]
    SPEED_RPM_FIELD_NUMBER: _ClassVar[int]
    TORQUE_NM_FIELD_NUMBER: _ClassVar[int]
    POWER_W_FIELD_NUMBER: _ClassVar[int]
    position: MotorPosition
    speed_rpm: float
    torque_nm: float
    power_w: float
    def __init__(self, position: _Optional[_Union[MotorPosition, str]] = ..., speed_rpm: _Optional[float] = ..., torque_nm: _Optional[float] = ..., power_w: _Optional[float] = ...) -> None: ...

class CommandEcho(_message.Message):
    __slots__ = ("seq", "steering_wheel_deg", "accelerator_pct", "brake_pct")
    SEQ_FIELD_NUMBER: _ClassVar[int]
    STEERING_WHEEL_DEG_FIELD_NUMBER: _ClassVar[int]
    ACCELERATOR_PCT_FIELD_NUMBER: _ClassVar[int]
    BRAKE_PCT_FIELD_NUMBER: _ClassVar[int]
    seq: int
    steering_wheel_deg: float
    accelerator_pct: float
    brake_pct: float
    def __init__(self, seq: _Optional[int] = ..., steering_wheel_deg: _Optional[float] = ..., accelerator_pct: _Optional[float] = ..., brake_pct: _Optional[float] = ...) -> None: ...

class Telemetry(_message.Message):
    __slots__ = ("header", "config", "battery_soc", "battery_voltage_v", "battery_current_a", "velocity_mps", "ax_mps2", "ay_mps2", "az_mps2", "yaw_rate_radps", "roll_rad", "pitch_rad", "heading_rad", "steering_wheel_deg", "accelerator_pct", "brake_pct", "motors", "wheel_speed_radps", "latitude_deg", "longitude_deg", "health", "faults", "echo", "commands_received", "auth", "commands_rejected_auth")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    CONFIG_FIELD_NUMBER: _ClassVar[int]
    BATTERY_SOC_FIELD_NUMBER: _ClassVar[int]
    BATTERY_VOLTAGE_V_FIELD_NUMBER: _ClassVar[int]
    BATTERY_CURRENT_A_FIELD_NUMBER: _ClassVar[int]
    VELOCITY_MPS_FIELD_NUMBER: _ClassVar[int]
    AX_MPS2_FIELD_NUMBER: _ClassVar[int]
    AY_MPS2_FIELD_NUMBER: _ClassVar[int]
    AZ_MPS2_FIELD_NUMBER: _ClassVar[int]
    YAW_RATE_RADPS_FIELD_NUMBER: _ClassVar[int]
    ROLL_RAD_FIELD_NUMBER: _ClassVar[int]
    PITCH_RAD_FIELD_NUMBER: _ClassVar[int]
    HEADING_RAD_FIELD_NUMBER: _ClassVar[int]
    STEERING_WHEEL_DEG_FIELD_NUMBER: _ClassVar[int]
    ACCELERATOR_PCT_FIELD_NUMBER: _ClassVar[int]
    BRAKE_PCT_FIELD_NUMBER: _ClassVar[int]
    MOTORS_FIELD_NUMBER: _ClassVar[int]
    WHEEL_SPEED_RADPS_FIELD_NUMBER: _ClassVar[int]
    LATITUDE_DEG_FIELD_NUMBER: _ClassVar[int]
    LONGITUDE_DEG_FIELD_NUMBER: _ClassVar[int]
    HEALTH_FIELD_NUMBER: _ClassVar[int]
    FAULTS_FIELD_NUMBER: _ClassVar[int]
    ECHO_FIELD_NUMBER: _ClassVar[int]
    COMMANDS_RECEIVED_FIELD_NUMBER: _ClassVar[int]
    AUTH_FIELD_NUMBER: _ClassVar[int]
    COMMANDS_REJECTED_AUTH_FIELD_NUMBER: _ClassVar[int]
    header: Header
    config: DrivetrainConfig
    battery_soc: float
    battery_voltage_v: float
    battery_current_a: float
    velocity_mps: float
    ax_mps2: float
    ay_mps2: float
    az_mps2: float
    yaw_rate_radps: float
    roll_rad: float
    pitch_rad: float
    heading_rad: float
    steering_wheel_deg: float
    accelerator_pct: float
    brake_pct: float
    motors: _containers.RepeatedCompositeFieldContainer[Motor]
    wheel_speed_radps: _containers.RepeatedScalarFieldContainer[float]
    latitude_deg: float
    longitude_deg: float
    health: HealthStatus
    faults: _containers.RepeatedScalarFieldContainer[str]
    echo: CommandEcho
    commands_received: int
    auth: Authenticator
    commands_rejected_auth: int
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., config: _Optional[_Union[DrivetrainConfig, str]] = ..., battery_soc: _Optional[float] = ..., battery_voltage_v: _Optional[float] = ..., battery_current_a: _Optional[float] = ..., velocity_mps: _Optional[float] = ..., ax_mps2: _Optional[float] = ..., ay_mps2: _Optional[float] = ..., az_mps2: _Optional[float] = ..., yaw_rate_radps: _Optional[float] = ..., roll_rad: _Optional[float] = ..., pitch_rad: _Optional[float] = ..., heading_rad: _Optional[float] = ..., steering_wheel_deg: _Optional[float] = ..., accelerator_pct: _Optional[float] = ..., brake_pct: _Optional[float] = ..., motors: _Optional[_Iterable[_Union[Motor, _Mapping]]] = ..., wheel_speed_radps: _Optional[_Iterable[float]] = ..., latitude_deg: _Optional[float] = ..., longitude_deg: _Optional[float] = ..., health: _Optional[_Union[HealthStatus, str]] = ..., faults: _Optional[_Iterable[str]] = ..., echo: _Optional[_Union[CommandEcho, _Mapping]] = ..., commands_received: _Optional[int] = ..., auth: _Optional[_Union[Authenticator, _Mapping]] = ..., commands_rejected_auth: _Optional[int] = ...) -> None: ...

class Mission(_message.Message):
    __slots__ = ("header", "mission_id", "geojson", "auth")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    MISSION_ID_FIELD_NUMBER: _ClassVar[int]
    GEOJSON_FIELD_NUMBER: _ClassVar[int]
    AUTH_FIELD_NUMBER: _ClassVar[int]
    header: Header
    mission_id: str
    geojson: str
    auth: Authenticator
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., mission_id: _Optional[str] = ..., geojson: _Optional[str] = ..., auth: _Optional[_Union[Authenticator, _Mapping]] = ...) -> None: ...

class GridEdge(_message.Message):
    __slots__ = ("from_node", "to_node")
    FROM_NODE_FIELD_NUMBER: _ClassVar[int]
    TO_NODE_FIELD_NUMBER: _ClassVar[int]
    from_node: str
    to_node: str
    def __init__(self, from_node: _Optional[str] = ..., to_node: _Optional[str] = ...) -> None: ...

class ContextEvent(_message.Message):
    __slots__ = ("header", "event_id", "kind", "intersection_id", "latitude_deg", "longitude_deg", "radius_m", "t_start", "t_end", "active", "closed_edges", "description", "auth")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    EVENT_ID_FIELD_NUMBER: _ClassVar[int]
    KIND_FIELD_NUMBER: _ClassVar[int]
    INTERSECTION_ID_FIELD_NUMBER: _ClassVar[int]
    LATITUDE_DEG_FIELD_NUMBER: _ClassVar[int]
    LONGITUDE_DEG_FIELD_NUMBER: _ClassVar[int]
    RADIUS_M_FIELD_NUMBER: _ClassVar[int]
    T_START_FIELD_NUMBER: _ClassVar[int]
    T_END_FIELD_NUMBER: _ClassVar[int]
    ACTIVE_FIELD_NUMBER: _ClassVar[int]
    CLOSED_EDGES_FIELD_NUMBER: _ClassVar[int]
    DESCRIPTION_FIELD_NUMBER: _ClassVar[int]
    AUTH_FIELD_NUMBER: _ClassVar[int]
    header: Header
    event_id: str
    kind: ContextKind
    intersection_id: str
    latitude_deg: float
    longitude_deg: float
    radius_m: float
    t_start: float
    t_end: float
    active: bool
    closed_edges: _containers.RepeatedCompositeFieldContainer[GridEdge]
    description: str
    auth: Authenticator
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., event_id: _Optional[str] = ..., kind: _Optional[_Union[ContextKind, str]] = ..., intersection_id: _Optional[str] = ..., latitude_deg: _Optional[float] = ..., longitude_deg: _Optional[float] = ..., radius_m: _Optional[float] = ..., t_start: _Optional[float] = ..., t_end: _Optional[float] = ..., active: _Optional[bool] = ..., closed_edges: _Optional[_Iterable[_Union[GridEdge, _Mapping]]] = ..., description: _Optional[str] = ..., auth: _Optional[_Union[Authenticator, _Mapping]] = ...) -> None: ...

class Alert(_message.Message):
    __slots__ = ("header", "id", "fingerprint", "kind", "severity", "status", "starts_at_sim", "ends_at_sim", "starts_at_wall_ns", "ends_at_wall_ns", "latitude_deg", "longitude_deg", "intersection_id", "expected", "observed", "summary", "evidence_json", "suppressed_reason")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    ID_FIELD_NUMBER: _ClassVar[int]
    FINGERPRINT_FIELD_NUMBER: _ClassVar[int]
    KIND_FIELD_NUMBER: _ClassVar[int]
    SEVERITY_FIELD_NUMBER: _ClassVar[int]
    STATUS_FIELD_NUMBER: _ClassVar[int]
    STARTS_AT_SIM_FIELD_NUMBER: _ClassVar[int]
    ENDS_AT_SIM_FIELD_NUMBER: _ClassVar[int]
    STARTS_AT_WALL_NS_FIELD_NUMBER: _ClassVar[int]
    ENDS_AT_WALL_NS_FIELD_NUMBER: _ClassVar[int]
    LATITUDE_DEG_FIELD_NUMBER: _ClassVar[int]
    LONGITUDE_DEG_FIELD_NUMBER: _ClassVar[int]
    INTERSECTION_ID_FIELD_NUMBER: _ClassVar[int]
    EXPECTED_FIELD_NUMBER: _ClassVar[int]
    OBSERVED_FIELD_NUMBER: _ClassVar[int]
    SUMMARY_FIELD_NUMBER: _ClassVar[int]
    EVIDENCE_JSON_FIELD_NUMBER: _ClassVar[int]
    SUPPRESSED_REASON_FIELD_NUMBER: _ClassVar[int]
    header: Header
    id: str
    fingerprint: str
    kind: str
    severity: Severity
    status: AlertStatus
    starts_at_sim: float
    ends_at_sim: float
    starts_at_wall_ns: int
    ends_at_wall_ns: int
    latitude_deg: float
    longitude_deg: float
    intersection_id: str
    expected: str
    observed: str
    summary: str
    evidence_json: str
    suppressed_reason: str
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., id: _Optional[str] = ..., fingerprint: _Optional[str] = ..., kind: _Optional[str] = ..., severity: _Optional[_Union[Severity, str]] = ..., status: _Optional[_Union[AlertStatus, str]] = ..., starts_at_sim: _Optional[float] = ..., ends_at_sim: _Optional[float] = ..., starts_at_wall_ns: _Optional[int] = ..., ends_at_wall_ns: _Optional[int] = ..., latitude_deg: _Optional[float] = ..., longitude_deg: _Optional[float] = ..., intersection_id: _Optional[str] = ..., expected: _Optional[str] = ..., observed: _Optional[str] = ..., summary: _Optional[str] = ..., evidence_json: _Optional[str] = ..., suppressed_reason: _Optional[str] = ...) -> None: ...

class AttackTrigger(_message.Message):
    __slots__ = ("kind", "t_sim", "turn_threshold_deg", "straight_threshold_deg", "peak_drop_frac")
    KIND_FIELD_NUMBER: _ClassVar[int]
    T_SIM_FIELD_NUMBER: _ClassVar[int]
    TURN_THRESHOLD_DEG_FIELD_NUMBER: _ClassVar[int]
    STRAIGHT_THRESHOLD_DEG_FIELD_NUMBER: _ClassVar[int]
    PEAK_DROP_FRAC_FIELD_NUMBER: _ClassVar[int]
    kind: str
    t_sim: float
    turn_threshold_deg: float
    straight_threshold_deg: float
    peak_drop_frac: float
    def __init__(self, kind: _Optional[str] = ..., t_sim: _Optional[float] = ..., turn_threshold_deg: _Optional[float] = ..., straight_threshold_deg: _Optional[float] = ..., peak_drop_frac: _Optional[float] = ...) -> None: ...

class WaveformPoint(_message.Message):
    __slots__ = ("t_rel_s", "offset_deg")
    T_REL_S_FIELD_NUMBER: _ClassVar[int]
    OFFSET_DEG_FIELD_NUMBER: _ClassVar[int]
    t_rel_s: float
    offset_deg: float
    def __init__(self, t_rel_s: _Optional[float] = ..., offset_deg: _Optional[float] = ...) -> None: ...

class AttackSpec(_message.Message):
    __slots__ = ("id", "vehicle_id", "profile", "magnitude_deg", "duration_s", "trigger", "period_s", "waveform", "stealth", "direction", "channel", "carrier", "magnitude_pct", "max_rate_deg_s", "max_rate_pct_s", "spoof_hold_s", "spoof_fault", "spoof_config", "forge_kind", "forge_radius_m")
    ID_FIELD_NUMBER: _ClassVar[int]
    VEHICLE_ID_FIELD_NUMBER: _ClassVar[int]
    PROFILE_FIELD_NUMBER: _ClassVar[int]
    MAGNITUDE_DEG_FIELD_NUMBER: _ClassVar[int]
    DURATION_S_FIELD_NUMBER: _ClassVar[int]
    TRIGGER_FIELD_NUMBER: _ClassVar[int]
    PERIOD_S_FIELD_NUMBER: _ClassVar[int]
    WAVEFORM_FIELD_NUMBER: _ClassVar[int]
    STEALTH_FIELD_NUMBER: _ClassVar[int]
    DIRECTION_FIELD_NUMBER: _ClassVar[int]
    CHANNEL_FIELD_NUMBER: _ClassVar[int]
    CARRIER_FIELD_NUMBER: _ClassVar[int]
    MAGNITUDE_PCT_FIELD_NUMBER: _ClassVar[int]
    MAX_RATE_DEG_S_FIELD_NUMBER: _ClassVar[int]
    MAX_RATE_PCT_S_FIELD_NUMBER: _ClassVar[int]
    SPOOF_HOLD_S_FIELD_NUMBER: _ClassVar[int]
    SPOOF_FAULT_FIELD_NUMBER: _ClassVar[int]
    SPOOF_CONFIG_FIELD_NUMBER: _ClassVar[int]
    FORGE_KIND_FIELD_NUMBER: _ClassVar[int]
    FORGE_RADIUS_M_FIELD_NUMBER: _ClassVar[int]
    id: str
    vehicle_id: str
    profile: str
    magnitude_deg: float
    duration_s: float
    trigger: AttackTrigger
    period_s: float
    waveform: _containers.RepeatedCompositeFieldContainer[WaveformPoint]
    stealth: bool
    direction: str
    channel: str
    carrier: str
    magnitude_pct: float
    max_rate_deg_s: float
    max_rate_pct_s: float
    spoof_hold_s: float
    spoof_fault: str
    spoof_config: str
    forge_kind: str
    forge_radius_m: float
    def __init__(self, id: _Optional[str] = ..., vehicle_id: _Optional[str] = ..., profile: _Optional[str] = ..., magnitude_deg: _Optional[float] = ..., duration_s: _Optional[float] = ..., trigger: _Optional[_Union[AttackTrigger, _Mapping]] = ..., period_s: _Optional[float] = ..., waveform: _Optional[_Iterable[_Union[WaveformPoint, _Mapping]]] = ..., stealth: _Optional[bool] = ..., direction: _Optional[str] = ..., channel: _Optional[str] = ..., carrier: _Optional[str] = ..., magnitude_pct: _Optional[float] = ..., max_rate_deg_s: _Optional[float] = ..., max_rate_pct_s: _Optional[float] = ..., spoof_hold_s: _Optional[float] = ..., spoof_fault: _Optional[str] = ..., spoof_config: _Optional[str] = ..., forge_kind: _Optional[str] = ..., forge_radius_m: _Optional[float] = ...) -> None: ...

class AttackList(_message.Message):
    __slots__ = ("attacks",)
    ATTACKS_FIELD_NUMBER: _ClassVar[int]
    attacks: _containers.RepeatedCompositeFieldContainer[AttackSpec]
    def __init__(self, attacks: _Optional[_Iterable[_Union[AttackSpec, _Mapping]]] = ...) -> None: ...

class AttackRecord(_message.Message):
    __slots__ = ("spec", "state", "t_start", "t_end", "modified")
    SPEC_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    T_START_FIELD_NUMBER: _ClassVar[int]
    T_END_FIELD_NUMBER: _ClassVar[int]
    MODIFIED_FIELD_NUMBER: _ClassVar[int]
    spec: AttackSpec
    state: str
    t_start: float
    t_end: float
    modified: int
    def __init__(self, spec: _Optional[_Union[AttackSpec, _Mapping]] = ..., state: _Optional[str] = ..., t_start: _Optional[float] = ..., t_end: _Optional[float] = ..., modified: _Optional[int] = ...) -> None: ...

class AttackStatus(_message.Message):
    __slots__ = ("forwarded", "modified", "attacks", "telemetry_rewritten", "active")
    FORWARDED_FIELD_NUMBER: _ClassVar[int]
    MODIFIED_FIELD_NUMBER: _ClassVar[int]
    ATTACKS_FIELD_NUMBER: _ClassVar[int]
    TELEMETRY_REWRITTEN_FIELD_NUMBER: _ClassVar[int]
    ACTIVE_FIELD_NUMBER: _ClassVar[int]
    forwarded: int
    modified: int
    attacks: _containers.RepeatedCompositeFieldContainer[AttackRecord]
    telemetry_rewritten: int
    active: int
    def __init__(self, forwarded: _Optional[int] = ..., modified: _Optional[int] = ..., attacks: _Optional[_Iterable[_Union[AttackRecord, _Mapping]]] = ..., telemetry_rewritten: _Optional[int] = ..., active: _Optional[int] = ...) -> None: ...
