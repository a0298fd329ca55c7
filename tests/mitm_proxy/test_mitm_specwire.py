"""AttackSpec on the wire: snake_case JSON, the proto3 JSON mapping and binary tod.v1.AttackSpec, all one spec."""

from __future__ import annotations

import json
from typing import Any

import pytest
from google.protobuf import json_format
from hypothesis import given, settings
from hypothesis import strategies as st

from tod_mitm_proxy import specwire
from tod_mitm_proxy.attacks import MAX_DURATION_S, MAX_MAGNITUDE_DEG, PROFILES, AttackSpec, Trigger
from tod_mitm_proxy.specwire import SpecError
from tod_proto import tod_pb2

SPECS = [
    AttackSpec(vehicle_id="van-1", profile="pulse", magnitude_deg=120.0, trigger=Trigger(kind="mid_turn"),
               stealth=True),
    AttackSpec(id="mine", vehicle_id="van-2", profile="sine", magnitude_deg=-30.0, duration_s=4.0, period_s=0.5),
    AttackSpec(vehicle_id="v", profile="ramp", trigger=Trigger(kind="at_time", t_sim=0.0)),  # t_sim 0 survives
    AttackSpec(vehicle_id="v", profile="freeze", trigger=Trigger(kind="turn_start", t_sim=12.5,
                                                                 straight_threshold_deg=0.0,
                                                                 turn_threshold_deg=45.0, peak_drop_frac=0.2)),
    AttackSpec(vehicle_id="v", profile="custom", waveform=[(0.0, 0.0), (0.5, 120.0), (1.5, 120.0), (2.0, 0.0)]),
    AttackSpec(vehicle_id="v", profile="maneuver_swap", magnitude_deg=360.0, duration_s=6.0),
    AttackSpec(vehicle_id="v", profile="bias", magnitude_deg=200.0, direction="oppose",
               trigger=Trigger(kind="turn_start")),
    AttackSpec(vehicle_id="v", profile="custom", waveform=[(0.0, 0.0), (1.0, 50.0)], direction="with"),
]


@pytest.mark.parametrize("spec", SPECS, ids=[s.profile for s in SPECS])
def test_every_form_reads_back_the_same_spec(spec: AttackSpec) -> None:
    msg = specwire.to_proto(spec)
    as_json = json_format.MessageToJson(msg)
    assert "vehicleId" in as_json  # really the camelCase mapping
    assert specwire.from_json(as_json) == spec
    assert specwire.from_binary(msg.SerializeToString()) == spec
    assert specwire.from_json(spec.model_dump_json()) == spec
    assert specwire.from_json(spec.model_dump_json(exclude_none=True)) == spec
    for media in ("application/x-protobuf", "application/protobuf", None, "zenoh/bytes"):
        assert specwire.from_payload(msg.SerializeToString(), media) == spec
    for media in ("application/json", "application/json; charset=utf-8", None, "text/plain"):
        assert specwire.from_payload(as_json.encode(), media) == spec


def test_proto_defaults_take_the_attackspec_defaults() -> None:
    spec = specwire.from_binary(tod_pb2.AttackSpec(vehicle_id="v", profile="pulse").SerializeToString())
    assert spec == AttackSpec(vehicle_id="v", profile="pulse")  # id assigned later, 2 s, trigger now
    spec = specwire.from_json('{"vehicleId": "v", "profile": "pulse", "trigger": {"kind": "turn_start"}}')
    assert spec.trigger == Trigger(kind="turn_start") and spec.trigger.t_sim is None
    # numbers as strings are part of the proto3 JSON mapping
    assert specwire.from_json('{"vehicleId": "v", "profile": "pulse", "magnitudeDeg": "45.5"}').magnitude_deg == 45.5


@pytest.mark.parametrize(
    ("doc", "field"),
    [
        ({"vehicleId": "v", "profile": "pulse", "magnitudeDeg": "NaN"}, "magnitude_deg"),
        ({"vehicleId": "v", "profile": "pulse", "durationS": -1}, "duration_s"),
        ({"vehicleId": "v", "profile": "sine"}, "period_s"),
        ({"vehicleId": "v/x", "profile": "pulse"}, "vehicle_id"),
        ({"vehicleId": "mitm", "profile": "pulse"}, "vehicle_id"),
        ({"vehicleId": "v", "profile": "lasers"}, "profile"),
        ({"vehicleId": "v", "profile": "pulse", "trigger": {"kind": "now", "tSim": 3}}, "trigger.t_sim"),
        ({"vehicleId": "v", "profile": "custom", "waveform": [{"tRelS": 1}, {"tRelS": 0.5}]}, "waveform"),
        ({"vehicleId": "v", "profile": "pulse", "surprise": 1}, "body"),  # unknown proto field
        ({"vehicleId": "v", "profile": "pulse", "magnitudeDeg": "lots"}, "body"),
        ({"vehicle_id": "v", "profile": "pulse", "stealth": 0}, "stealth"),  # strict types in snake_case too
        ({"vehicle_id": "v", "profile": "pulse", "magnitude_deg": "90"}, "magnitude_deg"),
        ({"vehicleId": "v", "profile": "freeze", "direction": "oppose"}, "direction"),
        ({"vehicleId": "v", "profile": "pulse", "magnitudeDeg": -5, "direction": "with"}, "direction"),
        ({"vehicle_id": "v", "profile": "pulse", "direction": "against"}, "direction"),
    ],
)
def test_errors_name_the_attackspec_field(doc: dict[str, Any], field: str) -> None:
    with pytest.raises(SpecError) as err:
        specwire.from_json(json.dumps(doc))
    assert field in [e["field"] for e in err.value.errors], err.value.errors
    assert field in err.value.detail or field == "body"


@pytest.mark.parametrize("data", [b"", b"[1, 2]", b"\xff\xfe", b"[" * 100_000, b"\x12\x03a/b\x1a\x05pulse"])
def test_garbage_is_a_spec_error_never_a_crash(data: bytes) -> None:
    with pytest.raises(SpecError):
        specwire.from_payload(data, None)
    with pytest.raises(SpecError):
        specwire.from_payload(data, "application/json")
    with pytest.raises(SpecError):
        specwire.from_payload(data, "application/x-protobuf")


_finite = st.floats(allow_nan=False, allow_infinity=False)


@st.composite
def specs(draw: st.DrawFn) -> AttackSpec:
    profile = draw(st.sampled_from(PROFILES))
    kind = draw(st.sampled_from(["now", "at_time", "turn_start", "mid_turn"]))
    turn = draw(st.floats(1.0, 500.0))
    trig: dict[str, Any] = {
        "kind": kind,
        "turn_threshold_deg": turn,
        "straight_threshold_deg": draw(st.floats(0.0, turn, exclude_max=True)),
        "peak_drop_frac": draw(st.floats(0.001, 0.999)),
    }
    if kind == "at_time":
        trig["t_sim"] = draw(st.floats(0.0, 1e6))
    elif kind != "now" and draw(st.booleans()):
        trig["t_sim"] = draw(st.floats(0.001, 1e6))  # 0 gates nothing: the proto form has no "absent"
    body: dict[str, Any] = {
        "vehicle_id": draw(st.from_regex(r"[A-Za-z0-9_-]{1,64}", fullmatch=True).filter(lambda v: v != "mitm")),
        "profile": profile,
        "magnitude_deg": draw(st.floats(-MAX_MAGNITUDE_DEG, MAX_MAGNITUDE_DEG)),
        "duration_s": draw(st.floats(0.01, MAX_DURATION_S)),
        "trigger": trig,
        "stealth": draw(st.booleans()),
    }
    directions = {"freeze": ["absolute"], "maneuver_swap": ["absolute", "oppose"]}.get(
        profile, ["absolute", "with", "oppose"])
    body["direction"] = draw(st.sampled_from(directions))
    if body["direction"] != "absolute":
        body["magnitude_deg"] = abs(body["magnitude_deg"])
    if draw(st.booleans()):
        body["id"] = draw(st.from_regex(r"[A-Za-z0-9_-]{1,64}", fullmatch=True))
    if profile == "sine":
        body["period_s"] = draw(st.floats(0.01, MAX_DURATION_S))
    if profile == "custom":
        ts = sorted(draw(st.sets(st.floats(0.0, MAX_DURATION_S), min_size=2, max_size=8)))
        body["waveform"] = [[t, draw(st.floats(-MAX_MAGNITUDE_DEG, MAX_MAGNITUDE_DEG))] for t in ts]
    return AttackSpec.model_validate(body)


@settings(max_examples=200, derandomize=True, database=None, deadline=None)
@given(specs())
def test_any_valid_spec_survives_every_wire_form(spec: AttackSpec) -> None:
    msg = specwire.to_proto(spec)
    assert specwire.from_json(json_format.MessageToJson(msg)) == spec
    assert specwire.from_binary(msg.SerializeToString()) == spec
    assert specwire.from_json(spec.model_dump_json()) == spec


@settings(max_examples=300, derandomize=True, database=None, deadline=None)
@given(st.recursive(st.none() | st.booleans() | _finite | st.text(max_size=8),
                    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(
                        st.sampled_from(["vehicleId", "vehicle_id", "profile", "trigger", "waveform", "tSim",
                                         "kind", "tRelS", "durationS", "x"]), inner, max_size=5),
                    max_leaves=20))
def test_any_json_document_is_a_spec_or_a_spec_error(doc: Any) -> None:
    try:
        spec = specwire.from_doc(doc)
    except SpecError as exc:
        assert exc.errors and all({"field", "message", "type"} <= set(e) for e in exc.errors)
    else:
        assert isinstance(spec, AttackSpec)


def test_attacks_file_forms() -> None:
    lst = tod_pb2.AttackList(attacks=[specwire.to_proto(s) for s in SPECS])
    assert specwire.specs_from_file(lst.SerializeToString()) == SPECS
    assert specwire.specs_from_file(json_format.MessageToJson(lst).encode()) == SPECS
    mixed = [json.loads(json_format.MessageToJson(specwire.to_proto(SPECS[0]))), SPECS[1].model_dump(mode="json")]
    assert specwire.specs_from_file(json.dumps(mixed).encode()) == SPECS[:2]
    with pytest.raises(SpecError, match=r"attacks\.1\.period_s"):
        specwire.specs_from_file(json.dumps([mixed[0], {"vehicleId": "v", "profile": "sine"}]).encode())
    with pytest.raises(SpecError):
        specwire.specs_from_file(b'{"not": "a list"}')


def test_booleans_are_not_numbers_in_either_form() -> None:
    for doc in ({"vehicleId": "v", "profile": "pulse", "durationS": False},
                {"vehicleId": "v", "profile": "pulse", "trigger": {"kind": "at_time", "tSim": True}},
                {"vehicleId": "v", "profile": "custom", "waveform": [{"tRelS": 0}, {"tRelS": 1, "offsetDeg": True}]},
                {"vehicle_id": "v", "profile": "pulse", "duration_s": True}):
        with pytest.raises(SpecError, match="number"):
            specwire.from_doc(doc)
