"""The compact :class:`tod_detector.residual.SentRing` is exactly the ``OrderedDict`` ring it replaced (issue 9:
the sent-command rings were ~250 KiB of a vehicle's ~290 KiB at 10,000 vehicles)."""

from __future__ import annotations

from collections import OrderedDict

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tod_detector import events
from tod_detector.residual import SEQ_MAX, SentCommand, SentRing


class DictRing:
    """The previous implementation, verbatim."""

    def __init__(self, size: int = 512) -> None:
        self.size = size
        self._d: OrderedDict[int, SentCommand] = OrderedDict()

    def add(self, seq: int, sw_deg: float, accel_pct: float, brake_pct: float) -> None:
        self._d[seq] = SentCommand(sw_deg, accel_pct, brake_pct)
        self._d.move_to_end(seq)
        while len(self._d) > self.size:
            self._d.popitem(last=False)

    def get(self, seq: int) -> SentCommand | None:
        return self._d.get(seq)

    def __len__(self) -> int:
        return len(self._d)


seqs = st.one_of(st.integers(0, 40), st.integers(0, SEQ_MAX), st.sampled_from([0, 1, SEQ_MAX - 1, SEQ_MAX]))
values = st.floats(allow_nan=False, width=64)
ops = st.lists(st.tuples(st.booleans(), seqs, values, values, values, st.booleans()), max_size=300)


@settings(max_examples=400, deadline=None)
@given(size=st.integers(1, 20), ops=ops, start=st.integers(0, 2**40), run=st.integers(0, 80))
def test_the_compact_ring_is_the_ordered_dict(size: int, ops: list[tuple[bool, int, float, float, float, bool]],
                                              start: int, run: int) -> None:
    ring, ref = SentRing(size), DictRing(size)
    script = [(True, start + k, 0.5 * k, 1.0, 0.0, k % 3 == 0) for k in range(run)] + ops  # consecutive first
    for add, seq, sw, acc, brk, twice in script:
        for _ in range(2 if twice else 1):  # twice: as a ring shared by two checks is fed
            if add:
                ring.add(seq, sw, acc, brk)
                ref.add(seq, sw, acc, brk)
        assert ring.get(seq) == ref.get(seq)
        assert len(ring) == len(ref) and bool(ring) == bool(ref)
    for seq in [*ref._d, *(s for _a, s, *_ in script), start - 1, start + run]:
        assert ring.get(seq) == ref.get(seq)
        cmd = ref.get(seq)
        assert ring.sw_deg(seq) == (cmd.sw_deg if cmd is not None else None)


def test_a_stream_with_restarts_and_repeats_keeps_the_last_512() -> None:
    ring, ref = SentRing(), DictRing()
    stream = [*range(1, 2000), *range(1, 700), *range(300, 400), *range(5000, 5600, 3), *range(690, 720)]
    for k, seq in enumerate(stream):
        for _ in range(2):  # the integrity check and the residual share the ring: each command is added twice
            ring.add(seq, float(k), 2.0, 3.0)
            ref.add(seq, float(k), 2.0, 3.0)
    assert len(ring) == len(ref) == 512
    for seq in range(0, 6000):
        assert ring.get(seq) == ref.get(seq)


def test_out_of_range_seqs_are_refused_and_never_found() -> None:
    ring = SentRing(4)
    for bad in (-1, SEQ_MAX + 1):
        with pytest.raises(ValueError):
            ring.add(bad, 0.0, 0.0, 0.0)
        assert ring.get(bad) is None
    with pytest.raises(ValueError):
        SentRing(0)


def test_the_core_gives_a_vehicle_one_ring_for_its_integrity_check_and_its_residual() -> None:
    from tod_detector.core import DetectorCore
    from tod_detector.residual import ResidualCalibration
    from tod_proto import codec, tod_pb2

    core = DetectorCore(residual=ResidualCalibration.load())
    for k in range(1, 600):
        cmd = tod_pb2.ControlCommand(header=codec.header("van-1", k, 0.1 * k), steering_wheel_deg=0.5 * k,
                                     accelerator_pct=20.0)
        core.on_command("van-1", events.command(cmd), 0.0)
    tr = core.tracks["van-1"]
    assert tr.residual is not None and tr.residual.sent is tr.commands.sent
    assert len(tr.commands.sent) == 512 and tr.commands.sent.get(599) == SentCommand(299.5, 20.0, 0.0)
    assert tr.commands.sent.get(87) is None and tr.commands.sent.get(88) == SentCommand(44.0, 20.0, 0.0)
    assert tr.commands.sent._end - tr.commands.sent._start == 512  # each command stored once
