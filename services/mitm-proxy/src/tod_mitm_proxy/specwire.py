"""The wire forms of an attack specification, all read into the one pydantic :class:`AttackSpec` (pure).

Accepted everywhere a spec comes in (REST body, Zenoh ``tod/mitm/attacks/start``,
``tod attack start --spec``, the proxy's ``--attacks-file``):

(a) **snake_case JSON**, the REST schema: ``{"vehicle_id", "profile", "magnitude_deg",
    "duration_s", "trigger": {"kind", "t_sim", ...}, "period_s", "waveform": [[t_rel_s,
    offset_deg], ...], "stealth", "direction", and the adaptive attacker's "channel", "carrier",
    "magnitude_pct", "max_rate_deg_s", "max_rate_pct_s", "spoof_hold_s", "spoof_fault",
    "spoof_config", "forge_kind", "forge_radius_m"}``;
(b) **the proto3 JSON mapping** of ``tod.v1.AttackSpec``, as written by
    ``google.protobuf.json_format.MessageToJson``: lowerCamelCase names
    (``vehicleId``, ``magnitudeDeg``, ``trigger.tSim``, ...), waveform points as objects
    ``{"tRelS", "offsetDeg"}``, fields at their default omitted, numbers possibly as
    strings (``"NaN"`` is then rejected by validation like any non-finite number);
(c) **binary** ``tod.v1.AttackSpec`` (``SerializeToString``).

Which JSON form: a document is read as (b) when it uses any lowerCamelCase name of
the proto that differs from its snake_case name, or gives a waveform point as an
object; otherwise as (a). (The proto JSON parser also accepts snake_case names, so a
mixed document is read as (b).)

Proto semantics (b, c) mapped onto AttackSpec: a field absent or at its proto default
takes the AttackSpec default: ``id ""`` -> assigned by the proxy, ``duration_s 0`` ->
2 s, ``period_s 0`` -> absent, no waveform -> absent, no trigger -> ``now``,
``trigger.kind ""`` -> ``now``, ``direction ""`` -> ``absolute``, ``channel ""`` -> ``steering``, and every other
adaptive field at 0 or ``""`` -> absent (its default: ``carrier`` pulse, ``magnitude_pct`` 0, the drift rate
2 deg/s or 1 %/s, no hold, the channel's fault, ``unknown`` config, ``weather`` within 150 m).
``trigger.t_sim`` 0 means "at 0" for ``at_time`` and
"no gate" otherwise (the same behaviour as an absent gate). The trigger thresholds
have explicit presence (``optional``), so 0 is kept. Then the AttackSpec rules apply,
and the errors name the AttackSpec field (snake_case) that is wrong.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from typing import Any

from google.protobuf import json_format
from google.protobuf.message import DecodeError
from pydantic import ValidationError

from tod_mitm_proxy.attacks import AttackSpec
from tod_proto import tod_pb2

#: Media types of the binary form (REST Content-Type, Zenoh query encoding).
PROTOBUF_MEDIA_TYPES = frozenset({"application/x-protobuf", "application/protobuf"})
JSON_MEDIA_TYPES = frozenset({"application/json", "text/json"})


def _camel_names(*descriptors: Any) -> frozenset[str]:
    return frozenset(f.json_name for d in descriptors for f in d.fields if f.json_name != f.name)


#: lowerCamelCase names that only the proto JSON mapping uses (vehicleId, tSim, tRelS, ...).
PROTO_JSON_NAMES = _camel_names(
    tod_pb2.AttackSpec.DESCRIPTOR, tod_pb2.AttackTrigger.DESCRIPTOR, tod_pb2.WaveformPoint.DESCRIPTOR
)
_TRIGGER_OPTIONAL = ("turn_threshold_deg", "straight_threshold_deg", "peak_drop_frac")
#: Adaptive fields with implicit presence: the proto default (0 / "") means absent.
_ADAPTIVE_STRINGS = ("channel", "carrier", "spoof_fault", "spoof_config", "forge_kind")
_ADAPTIVE_NUMBERS = ("magnitude_pct", "max_rate_deg_s", "max_rate_pct_s", "spoof_hold_s", "forge_radius_m")


def _number_names(d: Any) -> frozenset[str]:
    floats = (d.fields[0].TYPE_DOUBLE, d.fields[0].TYPE_FLOAT)
    return frozenset(n for f in d.fields if f.type in floats for n in (f.name, f.json_name))


_SPEC_NUMBERS = _number_names(tod_pb2.AttackSpec.DESCRIPTOR)
_TRIGGER_NUMBERS = _number_names(tod_pb2.AttackTrigger.DESCRIPTOR)
_POINT_NUMBERS = _number_names(tod_pb2.WaveformPoint.DESCRIPTOR)


class SpecError(ValueError):
    """An attack specification that must be refused (422); ``errors`` name the fields."""

    def __init__(self, errors: list[dict[str, str]], title: str = "Invalid attack specification") -> None:
        self.errors = errors
        self.title = title
        super().__init__(self.detail)

    @property
    def detail(self) -> str:
        return "; ".join(f"{e['field']}: {e['message']}" for e in self.errors[:10])

    @classmethod
    def one(cls, message: str, kind: str, field: str = "body") -> SpecError:
        return cls([{"field": field, "message": message[:500], "type": kind}])


def validation_errors(exc: ValidationError, strip: Iterable[str] = ()) -> list[dict[str, str]]:
    """pydantic errors as ``{"field": "trigger.t_sim", "message", "type"}`` (``strip``: leading loc parts)."""
    drop = set(strip)
    out: list[dict[str, str]] = []
    for e in exc.errors():
        parts = [str(p) for p in e.get("loc", ())]
        if parts and parts[0] in drop:
            parts = parts[1:]
        msg, kind = str(e.get("msg", "")), str(e.get("type", ""))
        out.append({"field": ".".join(parts) or "body", "message": msg, "type": kind})
    return out


def validate(body: Any) -> AttackSpec:
    """Validate as JSON in strict mode: exactly the types of the schema (``"stealth": 0`` or
    ``"magnitude_deg": "90"`` are refused), whatever form the body came in."""
    try:
        text = json.dumps(body, allow_nan=True)
    except (TypeError, ValueError, RecursionError) as exc:
        raise SpecError.one(f"not a JSON value: {exc}", "json_invalid") from None
    try:
        return AttackSpec.model_validate_json(text, strict=True)
    except ValidationError as exc:
        raise SpecError(validation_errors(exc)) from None


# -- proto <-> AttackSpec -----------------------------------------------------------------------------


def to_proto(spec: AttackSpec) -> tod_pb2.AttackSpec:
    """The proto twin of ``spec`` (lossless for every behaviour; see the module doc for the zero rules)."""
    t = spec.trigger
    msg = tod_pb2.AttackSpec(
        id=spec.id or "",
        vehicle_id=spec.vehicle_id,
        profile=spec.profile,
        magnitude_deg=spec.magnitude_deg,
        duration_s=spec.duration_s,
        period_s=spec.period_s or 0.0,
        stealth=spec.stealth,
        direction=spec.direction,
        channel="" if spec.channel == "steering" else spec.channel,
        carrier=spec.carrier or "",
        magnitude_pct=spec.magnitude_pct,
        max_rate_deg_s=spec.max_rate_deg_s or 0.0,
        max_rate_pct_s=spec.max_rate_pct_s or 0.0,
        spoof_hold_s=spec.spoof_hold_s or 0.0,
        spoof_fault=spec.spoof_fault or "",
        spoof_config=spec.spoof_config or "",
        forge_kind=spec.forge_kind or "",
        forge_radius_m=spec.forge_radius_m or 0.0,
        trigger=tod_pb2.AttackTrigger(
            kind=t.kind,
            t_sim=t.t_sim or 0.0,
            turn_threshold_deg=t.turn_threshold_deg,
            straight_threshold_deg=t.straight_threshold_deg,
            peak_drop_frac=t.peak_drop_frac,
        ),
    )
    for t_rel, off in spec.waveform or ():
        msg.waveform.add(t_rel_s=t_rel, offset_deg=off)
    return msg


def proto_body(msg: tod_pb2.AttackSpec) -> dict[str, Any]:
    """A proto AttackSpec as a snake_case body (not yet validated), with the proto defaults mapped."""
    body: dict[str, Any] = {
        "vehicle_id": msg.vehicle_id,
        "profile": msg.profile,
        "magnitude_deg": msg.magnitude_deg,
        "stealth": msg.stealth,
    }
    if msg.id:
        body["id"] = msg.id
    if msg.duration_s != 0.0:
        body["duration_s"] = msg.duration_s
    if msg.period_s != 0.0:
        body["period_s"] = msg.period_s
    if len(msg.waveform):
        body["waveform"] = [[p.t_rel_s, p.offset_deg] for p in msg.waveform]
    if msg.direction:
        body["direction"] = msg.direction
    for name in _ADAPTIVE_STRINGS:
        if getattr(msg, name):
            body[name] = getattr(msg, name)
    for name in _ADAPTIVE_NUMBERS:
        if getattr(msg, name) != 0.0:
            body[name] = getattr(msg, name)
    if msg.HasField("trigger"):
        t = msg.trigger
        kind = t.kind or "now"
        trig: dict[str, Any] = {"kind": kind}
        if kind == "at_time" or t.t_sim != 0.0:
            trig["t_sim"] = t.t_sim
        for name in _TRIGGER_OPTIONAL:
            if t.HasField(name):
                trig[name] = getattr(t, name)
        body["trigger"] = trig
    return body


def from_proto(msg: tod_pb2.AttackSpec) -> AttackSpec:
    return validate(proto_body(msg))


# -- JSON ---------------------------------------------------------------------------------------------


def is_proto_json(doc: dict[str, Any]) -> bool:
    """Whether a JSON object is in the proto3 JSON mapping form (see the module doc)."""
    if any(k in PROTO_JSON_NAMES for k in doc):
        return True
    trig = doc.get("trigger")
    if isinstance(trig, dict) and any(k in PROTO_JSON_NAMES for k in trig):
        return True
    wave = doc.get("waveform")
    return isinstance(wave, list) and any(isinstance(p, dict) for p in wave)


def body_from_doc(doc: Any) -> dict[str, Any]:
    """A parsed JSON object (either form) as a snake_case body, not yet validated (raises SpecError)."""
    if not isinstance(doc, dict):
        raise SpecError.one("an AttackSpec JSON object is required", "dict_type")
    if not is_proto_json(doc):
        return doc
    _no_bool_numbers(doc)
    msg = tod_pb2.AttackSpec()
    try:
        json_format.ParseDict(doc, msg)
    except (json_format.ParseError, ValueError, TypeError, RecursionError) as exc:
        first = str(exc).split("\n", 1)[0]
        raise SpecError.one(f"not the proto3 JSON mapping of tod.v1.AttackSpec: {first}", "proto_json") from None
    return proto_body(msg)


def _no_bool_numbers(doc: dict[str, Any]) -> None:
    """``true`` where the proto has a number: refused (the proto JSON parser would only warn)."""
    trig = doc.get("trigger")
    wave = doc.get("waveform")
    parts: list[tuple[str, Any, frozenset[str]]] = [("", doc, _SPEC_NUMBERS)]
    if isinstance(trig, dict):
        parts.append(("trigger.", trig, _TRIGGER_NUMBERS))
    if isinstance(wave, list):
        parts += [(f"waveform.{i}.", p, _POINT_NUMBERS) for i, p in enumerate(wave) if isinstance(p, dict)]
    for prefix, obj, names in parts:
        for k, v in obj.items():
            if k in names and isinstance(v, bool):
                raise SpecError.one("a number is required, not a boolean", "float_type", field=prefix + k)


def from_doc(doc: Any) -> AttackSpec:
    return validate(body_from_doc(doc))


def parse_json(data: bytes | str) -> Any:
    """JSON text -> value; raises SpecError (not JSON, not UTF-8, nested too deeply)."""
    try:
        return json.loads(data)
    except (ValueError, RecursionError) as exc:
        raise SpecError.one(f"not valid JSON: {str(exc)[:200]}", "json_invalid") from None


def from_json(data: bytes | str) -> AttackSpec:
    return from_doc(parse_json(data))


def _parse_binary(data: bytes) -> tod_pb2.AttackSpec:
    msg = tod_pb2.AttackSpec()
    try:
        msg.ParseFromString(data)
    except (DecodeError, RuntimeError, ValueError) as exc:
        raise SpecError.one(f"not a binary tod.v1.AttackSpec: {exc}", "proto_decode") from None
    return msg


def from_binary(data: bytes) -> AttackSpec:
    return from_proto(_parse_binary(data))


def body_from_bytes(data: bytes) -> dict[str, Any]:
    """A file's or payload's snake_case body, not yet validated: JSON (either form) when it parses as
    JSON, else binary ``tod.v1.AttackSpec`` (for ``tod attack start --spec``, whose flags then override)."""
    try:
        doc = json.loads(data)
    except (ValueError, RecursionError):
        return proto_body(_parse_binary(data))
    return body_from_doc(doc)


def media_type(value: str | None) -> str:
    """``"application/json; charset=utf-8"`` -> ``"application/json"`` ("" when absent)."""
    return (value or "").split(";", 1)[0].strip().lower()


def from_payload(data: bytes, media: str | None) -> AttackSpec:
    """A spec from a payload and its media type / Zenoh encoding.

    Protobuf media types -> binary; JSON media types (or ``+json``) -> JSON; anything
    else (no encoding, ``zenoh/bytes``, ``text/plain`` ...) -> JSON when the payload
    parses as JSON, else binary.
    """
    mt = media_type(media)
    if mt in PROTOBUF_MEDIA_TYPES:
        return from_binary(data)
    if mt in JSON_MEDIA_TYPES or mt.endswith("+json"):
        return from_json(data)
    try:
        doc = json.loads(data)
    except (ValueError, RecursionError):
        return from_binary(data)
    return from_doc(doc)


# -- files --------------------------------------------------------------------------------------------


def specs_from_file(data: bytes) -> list[AttackSpec]:
    """The ``--attacks-file`` forms: a JSON list of specs, ``{"attacks": [...]}`` (the JSON mapping of
    ``tod.v1.AttackList`` too), each element in either JSON form, or a binary ``tod.v1.AttackList``.

    Raises SpecError naming the element (``attacks.<i>.<field>``).
    """
    try:
        doc = json.loads(data)
    except (ValueError, RecursionError):
        lst = tod_pb2.AttackList()
        try:
            lst.ParseFromString(data)
        except (DecodeError, RuntimeError, ValueError) as exc:
            raise SpecError.one(f"neither JSON nor a binary tod.v1.AttackList: {exc}", "attacks_file") from None
        return _all(proto_body(m) for m in lst.attacks)
    if isinstance(doc, dict) and "attacks" in doc:
        doc = doc["attacks"]
    if not isinstance(doc, list):
        raise SpecError.one('a JSON list of AttackSpec or {"attacks": [...]} is required', "attacks_file")
    bodies: list[dict[str, Any]] = []
    for i, item in enumerate(doc):
        try:
            bodies.append(body_from_doc(item))
        except SpecError as exc:
            raise SpecError(_prefixed(i, exc.errors)) from None
    return _all(bodies)


def _prefixed(i: int, errors: list[dict[str, str]]) -> list[dict[str, str]]:
    return [{**e, "field": f"attacks.{i}" + ("" if e["field"] == "body" else "." + e["field"])} for e in errors]


def _all(bodies: Iterable[dict[str, Any]]) -> list[AttackSpec]:
    out: list[AttackSpec] = []
    for i, body in enumerate(bodies):
        try:
            out.append(validate(body))
        except SpecError as exc:
            raise SpecError(_prefixed(i, exc.errors)) from None
    return out

