"""The detector core's per-sample shortcuts (issue 9) answer what the plain code answers, bit for bit."""

from __future__ import annotations

import math
import random
from typing import Any

import numpy as np
from hypothesis import example, given, settings
from hypothesis import strategies as st

from tod_common.geo import GeoOrigin
from tod_common.maneuver import Maneuver
from tod_detector import events
from tod_detector.features import FEATURE_SETS, PHYSICS_COMMON, TOD_INPUTS, raw_indices, raw_row, telemetry_features
from tod_detector.reference import Reference, RefIntersection
from tod_proto import tod_pb2

F32_MAX = float(np.finfo(np.float32).max)
ROUNDS_TO_INF = (2.0 - 2.0**-24) * 2.0**127  # the midpoint between FLT_MAX and 2**128: the first double that does
EDGES = [F32_MAX, ROUNDS_TO_INF, math.nextafter(ROUNDS_TO_INF, 0.0), math.nextafter(ROUNDS_TO_INF, math.inf),
         1e39, 1e300, 5e-324, 0.0]
value = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-1e4, 1e4),
                  st.sampled_from(EDGES + [-x for x in EDGES]))


def _plain(msg: tod_pb2.Telemetry, fs: str) -> np.ndarray | str:
    """The row as the raw-row path builds it (or the error it raises)."""
    need = sum(1 for n in FEATURE_SETS[fs] if n.endswith("_speed_rpm"))
    if len(msg.motors) < need:
        return "motors"
    row = raw_row(events.telemetry(msg))[raw_indices(fs)]
    return row if bool(np.all(np.isfinite(row))) else "non-finite"


@settings(max_examples=400, deadline=None)
@given(st.lists(value, min_size=len(PHYSICS_COMMON) + len(TOD_INPUTS), max_size=len(PHYSICS_COMMON) + len(TOD_INPUTS)),
       st.lists(st.tuples(value, value, value), max_size=5), st.sampled_from(sorted(FEATURE_SETS)))
def test_a_feature_row_read_directly_is_the_raw_rows_selection(scalars: list[float],
                                                               motors: list[tuple[float, float, float]],
                                                               fs: str) -> None:
    msg = tod_pb2.Telemetry()
    for name, v in zip((*TOD_INPUTS, *PHYSICS_COMMON), scalars, strict=True):
        setattr(msg, name, v)
    for s, t, p in motors:
        msg.motors.add(speed_rpm=s, torque_nm=t, power_w=p)
    want = _plain(msg, fs)
    try:
        got: np.ndarray | str = telemetry_features(events.telemetry(msg), fs)
    except ValueError as exc:
        got = "motors" if "motors" in str(exc) else "non-finite"
    if isinstance(want, str):
        assert got == want
    else:
        assert isinstance(got, np.ndarray) and got.dtype == np.float32 and got.shape == want.shape
        assert got.tobytes() == want.tobytes()


coord = st.floats(-300.0, 300.0)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(coord, coord), min_size=1, max_size=30), st.tuples(coord, coord),
       st.one_of(st.floats(0.0, 120.0), st.sampled_from([0.0, 25.0, 40.0, 1e4, math.inf, math.nan, -1.0])),
       st.randoms(use_true_random=False))
# found by CI: a point a subnormal below the box's edge, at a distance hypot rounds down to the radius
@example([(0.0, -7.548039251717724e-43)], (0.0, 1.0), 1.0, random.Random(0))
def test_the_spatial_index_finds_the_intersections_a_scan_finds(points: list[tuple[float, float]],
                                                                at: tuple[float, float], radius: float,
                                                                rnd: Any) -> None:
    """Reference.near: every intersection within the radius, in route order, as a scan of all of them."""
    order = list(range(1, len(points) + 1))
    rnd.shuffle(order)
    its = tuple(RefIntersection(f"I{k}", x, y, 0.0, 0.0, Maneuver.LEFT, 10.0, 5.0, k, 0.0)
                for (x, y), k in zip(points, order, strict=True))
    ref = Reference("m", GeoOrigin(lon=0.0, lat=0.0), np.array([(-400.0, 0.0), (400.0, 0.0)]), its)
    x, y = at
    if not (math.isfinite(radius) and radius >= 0):
        want = []
    else:
        want = sorted((it for it in its if math.hypot(x - it.x, y - it.y) <= radius), key=lambda it: it.route_index)
    assert [it.id for it in ref.near(x, y, radius)] == [it.id for it in want]
