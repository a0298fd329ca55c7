"""Mission generator, GeoJSON round-trip and validation of untrusted mission documents."""

from __future__ import annotations

import copy
import itertools
import json
import math
import re
from typing import Any

import numpy as np
import pytest

from tod_common.maneuver import Maneuver
from tod_operator_sim import driver
from tod_operator_sim.cli import dump_geojson, load_mission, mission_main, shipped_mission_paths
from tod_operator_sim.context import RoadClosure, closure_after_intersection
from tod_operator_sim.grid import edge_key, maneuver_at
from tod_operator_sim.mission import (
    FLEET_FAST,
    FLEET_SLOW,
    MIN_WINDOW_S,
    WINDOW_MARGIN,
    from_geojson,
    generate_mission,
    to_geojson,
)
from tod_operator_sim.planner import PathGeometry, build_reference_path


def test_generator_is_deterministic_by_seed() -> None:
    assert generate_mission(7) == generate_mission(7)
    assert generate_mission(7).route_nodes != generate_mission(8).route_nodes
    assert generate_mission(7, "car-2").vehicle_id == "car-2"


@pytest.mark.parametrize("seed", range(0, 40))
def test_generated_missions_are_well_formed(seed: int) -> None:
    m = generate_mission(seed)
    nodes = m.route_nodes
    its = m.intersections
    assert 8 <= len(its) <= 12
    assert len(its) == len(nodes) - 2  # every interior node, not the first and last
    assert [it.route_index for it in its] == list(range(1, len(nodes) - 1))
    mans = [it.maneuver for it in its]
    assert mans.count(Maneuver.UTURN) == 1
    for mm in (Maneuver.STRAIGHT, Maneuver.LEFT, Maneuver.RIGHT):
        assert mans.count(mm) >= 2
    for a, b, c in zip(mans, mans[1:], mans[2:], strict=False):
        assert not (a == b == c and a in (Maneuver.LEFT, Maneuver.RIGHT))
    assert all(m.grid.contains(n) for n in nodes)
    edges = [edge_key(a, b) for a, b in itertools.pairwise(nodes)]
    # only the street driven back after the U-turn repeats
    u = mans.index(Maneuver.UTURN) + 1
    assert edges[u - 1] == edges[u]
    rest = edges[:u] + edges[u + 1 :]
    assert len(set(rest)) == len(rest)
    for it in its:
        assert it.maneuver is maneuver_at(nodes[it.route_index - 1], it.node, nodes[it.route_index + 1])
        assert (it.x, it.y) == m.grid.xy(it.node)
        assert it.window_s >= MIN_WINDOW_S
    # each window holds the fleet's fastest and slowest plan, widened by the margin
    fast = build_reference_path(m.grid, nodes, FLEET_FAST, PathGeometry())
    slow = build_reference_path(m.grid, nodes, FLEET_SLOW, PathGeometry())
    for it in its:
        t_fast = fast.travel_time_to(fast.node_s[it.route_index])
        t_slow = slow.travel_time_to(slow.node_s[it.route_index])
        assert it.eta_s - it.window_s <= (1 - WINDOW_MARGIN) * t_fast + 0.1
        assert it.eta_s + it.window_s >= (1 + WINDOW_MARGIN) * t_slow - 0.1
        assert it.eta_s + it.window_s <= (1 + WINDOW_MARGIN) * t_slow + 2 * MIN_WINDOW_S
    etas = [it.eta_s for it in its]
    assert etas == sorted(etas) and etas[0] > 5.0
    assert 100.0 < etas[-1] < 400.0  # the whole mission takes about 2-6 minutes


def test_the_fleet_envelope_covers_every_driver_profile() -> None:
    """The time windows are sized on FLEET_FAST/FLEET_SLOW: every operator profile must drive inside them."""
    kinds = {**driver._KIND_RANGES, "fixed": {  # DriverStyle.sample's ranges
        "cruise_kmh": (30.0, 40.0), "turn_kmh": (12.0, 18.0), "uturn_kmh": (6.0, 8.0), "decel_mps2": (1.5, 2.0),
        "accel_mps2": (1.0, 1.8)}}
    rng = np.random.default_rng(0)
    assert all(FLEET_SLOW.cruise_mps * 3.6 <= driver.DriverStyle.sample(rng).cruise_kmh <= FLEET_FAST.cruise_mps
               * 3.6 for _ in range(200))
    for kind, r in kinds.items():
        for name, plan_name in (("cruise_kmh", "cruise_mps"), ("turn_kmh", "turn_mps"), ("uturn_kmh", "uturn_mps")):
            lo, hi = r[name]
            assert getattr(FLEET_SLOW, plan_name) * 3.6 <= lo + 1e-9 and hi <= getattr(FLEET_FAST, plan_name) * 3.6 \
                + 1e-9, (kind, name)
        for name in ("decel_mps2", "accel_mps2"):
            lo, hi = r[name]
            assert getattr(FLEET_SLOW, name) <= lo and hi <= getattr(FLEET_FAST, name), (kind, name)


@pytest.mark.parametrize("seed", [1, 2, 3, 11])
def test_geojson_round_trip(seed: int) -> None:
    m = generate_mission(seed, "veh_9")
    doc = json.loads(json.dumps(to_geojson(m)))
    assert from_geojson(doc) == m
    assert from_geojson(json.loads(dump_geojson(to_geojson(m)))) == m
    assert doc["type"] == "FeatureCollection"
    route = doc["features"][0]
    assert route["geometry"]["type"] == "LineString"
    lon, lat = route["geometry"]["coordinates"][0]
    assert -180 <= lon <= 180 and -90 <= lat <= 90
    pts = doc["features"][1:]
    assert {p["properties"]["maneuver"] for p in pts} <= {"st", "lt", "rt", "ut"}
    assert all(p["geometry"]["type"] == "Point" for p in pts)


def test_shipped_missions_match_the_generator() -> None:
    paths = shipped_mission_paths()
    assert len(paths) >= 3
    for p in paths:
        m = load_mission(p)
        seed = int(m.mission_id.removeprefix("mission-"))
        assert m == generate_mission(seed, m.vehicle_id), f"{p.name} is stale: regenerate it"


def _doc() -> dict[str, Any]:
    doc: dict[str, Any] = json.loads(json.dumps(to_geojson(generate_mission(2))))
    return doc


def _bad(mutate: Any, match: str) -> None:
    d = _doc()
    mutate(d)
    with pytest.raises(ValueError, match=match):
        from_geojson(d)


def _set(path: list[Any], value: Any) -> Any:
    def f(d: Any) -> None:
        for k in path[:-1]:
            d = d[k]
        d[path[-1]] = value

    return f


def _del(path: list[Any]) -> Any:
    def f(d: Any) -> None:
        for k in path[:-1]:
            d = d[k]
        del d[path[-1]]

    return f


@pytest.mark.parametrize(
    ("mutate", "match"),
    [
        (_set(["type"], "Feature"), "FeatureCollection"),
        (_del(["features"]), "missing field 'features'"),
        (_set(["features"], {}), "features must be a list"),
        (_del(["features", 0]), "exactly one LineString"),
        (_del(["features", 0, "properties", "mission_id"]), "missing field 'mission_id'"),
        (_set(["features", 0, "properties", "vehicle_id"], "a/b#"), "vehicle_id must match"),
        (_set(["features", 1, "properties", "maneuver"], "left"), "maneuver must be one of st, lt, rt, ut"),
        (_set(["features", 1, "properties", "maneuver"], "rt"), "contradicts the route"),
        (_set(["features", 1, "properties", "eta_s"], math.nan), "eta_s must be finite"),
        (_set(["features", 1, "properties", "eta_s"], "12"), "eta_s must be a number"),
        (_set(["features", 1, "properties", "window_s"], -1.0), "window_s"),
        (_del(["features", 2, "properties", "id"]), "missing field 'id'"),
        (_set(["features", 2, "properties", "id"], "I01"), "duplicate id"),
        (_set(["features", 0, "geometry", "coordinates", 0], [math.inf, 48.0]), "must be finite"),
        (_set(["features", 0, "geometry", "coordinates", 0], [200.0, 48.0]), "longitude 200.0 out of range"),
        (_set(["features", 1, "geometry", "coordinates"], [11.5, 95.0]), "latitude 95.0 out of range"),
        (_set(["features", 1, "geometry", "coordinates"], [11.0, 48.0]), "away from its grid node"),
        (_set(["features", 0, "properties", "grid", "nx"], 10**9), "grid nx"),
        (_set(["features", 0, "properties", "grid", "block_m"], math.nan), "block_m"),
        (_set(["features", 0, "properties", "route_nodes", 3], [7, 7]), "not adjacent"),
        (_set(["features", 0, "properties", "route_nodes", 0], [-1, 0]), "outside"),
        (_set(["features", 0, "properties", "route_nodes", 0], [True, 0]), "must be an integer"),
        (_set(["features", 1, "geometry", "type"], "Polygon"), "LineString or Point"),
        (_set(["features", 0, "properties", "schema"], "tod-mission/99"), "unsupported schema"),
    ],
)
def test_malformed_geojson_is_rejected_with_a_clear_message(mutate: Any, match: str) -> None:
    _bad(mutate, match)


def test_too_many_features_and_non_objects() -> None:
    d = _doc()
    d["features"] = d["features"] + [copy.deepcopy(d["features"][1]) for _ in range(10_001)]
    with pytest.raises(ValueError, match="too many features"):
        from_geojson(d)
    junks: list[Any] = [None, [], "x", 3]
    for junk in junks:
        with pytest.raises(ValueError):
            from_geojson(junk)
    # NaN straight from JSON text (Python's json accepts the NaN literal)
    text = re.sub(r"\"eta_s\": [0-9.]+", "\"eta_s\": NaN", json.dumps(_doc()), count=1)
    assert "NaN" in text
    with pytest.raises(ValueError, match="finite"):
        from_geojson(json.loads(text))


def test_road_closure_context_event() -> None:
    m = generate_mission(2)
    c = closure_after_intersection(m, "I03", t_start_s=10.0)
    k = m.intersection("I03").route_index
    assert c.edge == edge_key(m.route_nodes[k], m.route_nodes[k + 1])
    assert c.kind == "closure" and c.intersection_id == "I03"
    assert not c.is_active(9.9) and c.is_active(10.0)
    with pytest.raises(ValueError):
        RoadClosure("c", (0, 0), (2, 0), 0.0)
    with pytest.raises(ValueError):
        RoadClosure("c", (0, 0), (1, 0), math.nan)


def test_cli_generate_and_show(tmp_path: Any, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "m.geojson"
    assert mission_main(["generate", "--seed", "5", "--out", str(out), "--vehicle", "van-7"]) == 0
    m = load_mission(out)
    assert m.vehicle_id == "van-7" and m == generate_mission(5, "van-7")
    assert mission_main(["show", str(out)]) == 0
    shown = capsys.readouterr().out
    assert "mission-0005" in shown and "I01" in shown and "maneuvers:" in shown
    bad = tmp_path / "bad.geojson"
    bad.write_text('{"type": "FeatureCollection", "features": 3}')
    assert mission_main(["show", str(bad)]) == 2
    assert "features must be a list" in capsys.readouterr().err
    assert mission_main(["generate", "--seed", "1", "--vehicle", "bad id!"]) == 2
