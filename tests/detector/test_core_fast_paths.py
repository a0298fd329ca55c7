"""The detector core's per-sample shortcuts (issue 9) answer what the plain code answers, bit for bit."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from tod_detector.features import FEATURE_SETS, PHYSICS_COMMON, TOD_INPUTS, raw_indices, raw_row, telemetry_features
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
    row = raw_row(msg)[raw_indices(fs)]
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
        got: np.ndarray | str = telemetry_features(msg, fs)
    except ValueError as exc:
        got = "motors" if "motors" in str(exc) else "non-finite"
    if isinstance(want, str):
        assert got == want
    else:
        assert isinstance(got, np.ndarray) and got.dtype == np.float32 and got.shape == want.shape
        assert got.tobytes() == want.tobytes()
