"""The detector built for throughput (issue 9 item 2): each shortcut gives the answers of the plain path."""

from __future__ import annotations

import itertools
import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st
from prometheus_client import CollectorRegistry, Histogram

from tod_common.geo import GeoOrigin
from tod_common.zenoh_io import Inbox, Received, declare_publisher, make_config
from tod_detector import events
from tod_detector.core import CoreConfig, DetectorCore
from tod_detector.reference import NearMatcher, Reference, parse_reference
from tod_detector.route_monitor import RouteMonitor
from tod_detector.service import LAG_BUCKETS, DetectorService, observe_many
from tod_detector.store_sqlite import SqliteAlertRepository
from tod_operator_sim.mission import generate_mission, to_geojson
from tod_proto import codec, keys, tod_pb2


def _same(a: tuple[float, float], b: tuple[float, float]) -> bool:
    """Bit for bit (NaN equal to NaN)."""
    return all((u == v and math.copysign(1.0, u) == math.copysign(1.0, v)) or (math.isnan(u) and math.isnan(v))
               for u, v in zip(a, b, strict=True))


def _route(points: list[tuple[float, float]]) -> Reference:
    return Reference("m", GeoOrigin(lon=0.0, lat=0.0), np.array(points, dtype=np.float64), ())


coord = st.floats(-500.0, 500.0, allow_nan=False)
grid = st.integers(-4, 4).map(lambda k: 120.0 * k)
routes = st.one_of(
    st.lists(st.tuples(coord, coord), min_size=2, max_size=40),  # anything, loops and zero-length segments too
    st.lists(st.tuples(grid, grid), min_size=2, max_size=60),  # grid streets, often crossing themselves
)
steps = st.lists(st.tuples(st.floats(-30.0, 30.0), st.floats(-30.0, 30.0), st.booleans()), min_size=1, max_size=80)


@settings(max_examples=300, deadline=None)
@given(routes, st.tuples(coord, coord), steps)
def test_near_matching_is_the_full_search(points: list[tuple[float, float]], start: tuple[float, float],
                                          walk: list[tuple[float, float, bool]]) -> None:
    """A random walk (steps up to 30 m, some jumps anywhere) matched near the previous match gives the full
    search's distance and arc length bit for bit at every point."""
    ref = _route(points)
    near = NearMatcher(ref)
    x, y = start
    for dx, dy, jump in walk:
        x, y = (dx * 17.0, dy * 17.0) if jump else (x + dx, y + dy)
        assert _same(near.match(x, y), ref.match(x, y)), (x, y)


def test_near_matching_on_points_exactly_on_vertices_and_ties() -> None:
    """Points on vertices and on the mid-line between two parallel passes of a route (exact ties) get the full
    search's answer, the lowest segment first like argmin; non-finite points too."""
    ref = _route([(0.0, 0.0), (100.0, 0.0), (100.0, 20.0), (0.0, 20.0), (0.0, 0.0), (100.0, 0.0)])
    near = NearMatcher(ref)
    pts = [(float(x), 10.0) for x in range(0, 101, 5)] + [tuple(p) for p in ref.route_xy.tolist()]
    pts += [(50.0, 0.0), (50.0, 1e-9), (math.nan, 0.0), (math.inf, 1.0), (1e12, 0.0), (50.0, 10.0)]
    with np.errstate(invalid="ignore", over="ignore"):  # the full search on inf (never finite wire values)
        for x, y in pts:
            assert _same(near.match(x, y), ref.match(x, y)), (x, y)
    assert near.near_searches > 0 and near.full_searches > 0


def test_near_matching_on_shipped_missions_driven_along_the_route() -> None:
    """Every generated mission driven along its route at 1 m steps with a lateral offset, and off route:
    the same answers, with most samples served without a full search."""
    for seed in (1, 111, 192, 7, 8):
        m = generate_mission(seed, "van-1")
        ref = parse_reference(json.dumps(to_geojson(m)))
        near = NearMatcher(ref)
        xy = ref.route_xy
        for (xa, ya), (xb, yb) in zip(xy[:-1].tolist(), xy[1:].tolist(), strict=True):
            n = max(1, round(math.hypot(xb - xa, yb - ya)))
            for k in range(n):
                x, y = xa + (xb - xa) * k / n + 1.7, ya + (yb - ya) * k / n - 0.9
                assert _same(near.match(x, y), ref.match(x, y)), (seed, x, y)
        assert near.full_searches * 5 < near.near_searches, (near.full_searches, near.near_searches)


def test_abs_of_a_complex_is_the_hypot_of_numpy_bit_for_bit() -> None:
    """The near matcher's distance, ``abs(complex(ex, ey))``, is libm's hypot() as numpy's full search calls it:
    equal bit for bit on 600,000 points of every scale the route's frame holds (math.hypot is not: it differs by
    an ulp in ~0.15 % of them, so it would change answers at a rounding edge)."""
    rng = np.random.default_rng(9)
    n = 100_000
    differ = 0
    for scale in (1e-6, 1e-2, 1.0, 30.0, 1e4, 1e7):
        a = rng.normal(0.0, scale, n)
        b = a * rng.choice([0.0, 1e-9, 1e-3, 1.0, 1e3], n) + rng.normal(0.0, scale, n)
        full = np.hypot(a, b).tolist()
        ours = [abs(complex(x, y)) for x, y in zip(a.tolist(), b.tolist(), strict=True)]
        assert ours == full, scale
        differ += sum(math.hypot(x, y) != h for x, y, h in zip(a.tolist(), b.tolist(), full, strict=True))
    assert differ > 0  # the reason math.hypot is not used


class _FullSearch:
    def __init__(self, ref: Reference) -> None:
        self.match = ref.match


def test_route_monitor_with_near_matching_is_the_monitor_with_the_full_search() -> None:
    """The route monitor (which matches near the previous match) ends every sample in the state the full
    search gives it: progress, corridor, excursions, their maximum distance, over a drive with detours."""
    m = generate_mission(111, "van-1")
    ref = parse_reference(json.dumps(to_geojson(m)))
    mon, full = RouteMonitor(ref), RouteMonitor(ref)
    full._matcher = _FullSearch(ref)  # type: ignore[assignment]
    rng = np.random.default_rng(3)
    t = 0.0
    xy = ref.route_xy.tolist()
    for n, ((xa, ya), (xb, yb)) in enumerate(itertools.pairwise(xy)):
        off = (45.0 + 20.0 * rng.standard_normal(), 45.0) if n % 4 == 2 else (0.0, 0.0)
        for k in range(20):
            x, y = xa + (xb - xa) * k / 20 + off[0], ya + (yb - ya) * k / 20 + off[1]
            h = math.atan2(yb - ya, xb - xa)
            assert mon.update(t, x, y, h) == full.update(t, x, y, h)
            assert (mon.progress_m, mon.off_route, mon.excursions, mon.max_off_m) == \
                (full.progress_m, full.off_route, full.excursions, full.max_off_m)
            t += 0.1
    assert mon.excursions > 0 and mon.progress_m > 0.5 * float(ref._cum[-1])



@settings(max_examples=200, deadline=None)
@given(st.integers(0, 400), st.lists(st.tuples(st.floats(-700.0, 700.0), st.floats(-700.0, 700.0)), min_size=1,
                                     max_size=40),
       st.sampled_from([(0.0, 0.0), (25.0, 40.0), (25.0, 25.0), (1.0, 400.0), (10.0, 5000.0), (30.0, 20.0),
                        (-1.0, 40.0), (25.0, math.inf), (math.nan, 40.0)]))
def test_near_pair_is_two_near_lookups(seed: int, pts: list[tuple[float, float]], radii: tuple[float, float]) -> None:
    """One walk for two radii gives each radius's lookup exactly (members, order, ties in route order), points
    on and beside the intersections, cell edges, huge and bad radii and non-finite points too."""
    ref = parse_reference(json.dumps(to_geojson(generate_mission(seed, "van-1"))))
    r_in, r_out = radii
    extra = [(it.x + dx, it.y + dy) for it in ref.intersections[:3] for dx, dy in ((0.0, 0.0), (r_in, 0.0),
                                                                                   (0.0, -r_out), (64.0, 0.0))]
    for x, y in [*pts, *extra, (math.nan, 0.0), (math.inf, 1.0), (0.0, 0.0)]:
        assert ref.near_pair(x, y, r_in, r_out) == (ref.near(x, y, r_in), ref.near(x, y, r_out)), (x, y)


def test_route_monitor_with_the_gate_lookup_is_the_monitor_without_it() -> None:
    """A monitor that finds the approach gate's intersections in its zone lookup (``gate_m``) answers
    ``update`` and ``approaching`` as one that looks them up again, over drives through every intersection."""
    from tod_detector.physics_stage import GATE_M

    for seed in (1, 111, 192):
        ref = parse_reference(json.dumps(to_geojson(generate_mission(seed, "van-1"))))
        mon, plain = RouteMonitor(ref, gate_m=GATE_M), RouteMonitor(ref)
        t = 0.0
        asked = 0
        for (xa, ya), (xb, yb) in itertools.pairwise(ref.route_xy.tolist()):
            h = math.atan2(yb - ya, xb - xa)
            for k in range(25):
                x, y = xa + (xb - xa) * k / 25 + 0.7, ya + (yb - ya) * k / 25 - 1.3
                assert mon.update(t, x, y, h) == plain.update(t, x, y, h)
                for within in (GATE_M, 10.0):
                    got = mon.approaching(x, y, h, within)
                    assert got == plain.approaching(x, y, h, within)
                    asked += got is not None
                t += 0.1
        assert mon.passed == plain.passed and mon.passed > 0 and asked > 0


# -- loss the detector causes itself (overload) -------------------------------------------------------------

def _cmd(vid: str, k: int) -> tod_pb2.ControlCommand:
    return tod_pb2.ControlCommand(header=codec.header(vid, k, 0.1 * k), steering_wheel_deg=10.0 + k,
                                  accelerator_pct=20.0)


def _tel(vid: str, k: int, echo: int) -> tod_pb2.Telemetry:
    t = tod_pb2.Telemetry(header=codec.header(vid, k, 0.1 * k), config=tod_pb2.DRIVETRAIN_CONFIG_EV2,
                          velocity_mps=5.0, latitude_deg=48.1 + 1e-5 * k, longitude_deg=11.5,
                          health=tod_pb2.HEALTH_STATUS_OK, battery_soc=0.9)
    t.echo.CopyFrom(tod_pb2.CommandEcho(seq=echo, steering_wheel_deg=10.0 + echo, accelerator_pct=20.0))
    return t


def _wait(cond: Callable[[], bool], what: str) -> None:
    deadline = time.monotonic() + 15.0
    while not cond():
        assert time.monotonic() < deadline, what
        time.sleep(0.01)


def test_gaps_made_by_the_detectors_own_queue_raise_no_alert_and_wire_gaps_still_do(
        zenoh_endpoint: str, zenoh_client: Any, tmp_path: Path) -> None:
    """Over real Zenoh: a burst that overflows the ingest queue drops telemetry and commands; the gaps they
    leave raise no integrity.stream_gap and the echoes of the shed commands no integrity.command_mismatch
    (both counted in metrics instead). The same gaps made on the wire (never published) still raise both."""
    reg = CollectorRegistry()
    repo = SqliteAlertRepository(str(tmp_path / "a.sqlite"))
    # the shed-echo windows (2 s by default) widened: on a loaded machine the burst, its drain and the resumed
    # telemetry can take longer than 2 s, and the excuse being timed is not what this test checks
    core = DetectorCore(CoreConfig(max_vehicles=8, stale_after_s=300.0, shed_grace_s=120.0))
    svc = DetectorService(zenoh_client, core, repo, reg, queue_size=40, shed_window_s=120.0)
    svc.declare()
    pub_session = zenoh.open(make_config("client", connect=[zenoh_endpoint]))
    pubs: dict[str, Any] = {}

    def put(vid: str, stream: str, msg: Any) -> None:
        key = keys.vehicle_key(vid, stream)
        if key not in pubs:
            pubs[key] = declare_publisher(pub_session, key)
        pubs[key].put(msg.SerializeToString())

    def metric(name: str, **labels: str) -> float:
        return reg.get_sample_value(name, labels) or 0.0

    def overflowed() -> float:
        return metric("tod_detector_rejected_messages_total", reason="overflow")

    alerts: list[Any] = []

    def drain() -> None:
        while (item := svc.inbox.get(timeout=0.2)) is not None:
            alerts.extend(svc.handle(item))

    try:
        # shed: 40 queued (telemetry, then commands 1..20), then 21..30 of both dropped by the full queue. In three
        # steps, each queued before the next is sent: the two streams' drains hand over whole batches, so one burst
        # of both would leave to their scheduling which of the two streams the full queue sheds
        shed, wire = "van-shed", "van-wire"
        for k in range(1, 21):
            put(shed, keys.TELEMETRY, _tel(shed, k, k))
        _wait(lambda: svc.inbox.qsize() == 20, "telemetry 1..20 queued")
        for k in range(1, 31):
            put(shed, keys.CMD_OPERATOR, _cmd(shed, k))
        _wait(lambda: overflowed() >= 10, "commands 21..30 overflow the queue")
        for k in range(21, 31):
            put(shed, keys.TELEMETRY, _tel(shed, k, k))
        _wait(lambda: overflowed() >= 20, "telemetry 21..30 overflow the queue")
        assert svc.inbox.qsize() == 40 and overflowed() == 20
        drain()

        def settle(n: int) -> None:  # wait until the n messages just published are queued, then handle them
            _wait(lambda: svc.inbox.qsize() == n, f"{n} messages queued")
            drain()

        for k in range(31, 39):  # telemetry resumes first, echoing the shed commands 21..28
            put(shed, keys.TELEMETRY, _tel(shed, k, k - 10))
        put(shed, keys.CMD_OPERATOR, _cmd(shed, 31))
        settle(9)
        # the same gaps made on the wire (no queue overflow): commands 21..30 and telemetry 21..30 never sent
        for k in range(1, 21):
            put(wire, keys.CMD_OPERATOR, _cmd(wire, k))
            put(wire, keys.TELEMETRY, _tel(wire, k, k))
        settle(40)
        for k in range(31, 39):
            put(wire, keys.TELEMETRY, _tel(wire, k, k - 10))
        put(wire, keys.CMD_OPERATOR, _cmd(wire, 31))
        settle(9)
        svc.sweep()
        assert overflowed() == 20
        kinds = {(a.vehicle_id, str(a.kind)) for a in alerts}
        assert (shed, "integrity.stream_gap") not in kinds and (shed, "integrity.command_mismatch") not in kinds
        assert (wire, "integrity.stream_gap") in kinds and (wire, "integrity.command_mismatch") in kinds
        gaps = sorted((a.evidence["stream"], a.evidence["missing"]) for a in alerts
                      if a.vehicle_id == wire and str(a.kind) == "integrity.stream_gap")
        assert gaps == [("cmd/operator", 10), ("telemetry", 10)]
        # the 20 dropped: commands and telemetry 21..30, the last C commands and the last T telemetry samples
        shed_cmds = int(metric("tod_detector_shed_gap_messages_total", stream=keys.CMD_OPERATOR))
        shed_tel = int(metric("tod_detector_shed_gap_messages_total", stream=keys.TELEMETRY))
        assert shed_cmds + shed_tel == 20 and shed_cmds == shed_tel == 10
        # every echo the detector handled of a command it shed is excused (the burst's telemetry 1..30-T echoes its
        # own seq, the resumed 31..38 echo 21..28); an echo handled before its own command (the two keys' callbacks
        # interleave) is unknown at that moment and excused too, so that is a lower bound, the echoes handled the
        # upper one
        shed_seqs = set(range(31 - shed_cmds, 31))
        echoes = [*range(1, 31 - shed_tel), *range(21, 29)]
        of_shed = sum(1 for e in echoes if e in shed_seqs)
        assert of_shed >= 5  # the interleaving left commands to shed and echo
        assert of_shed <= metric("tod_detector_shed_echoes_excused_total") <= len(echoes)
    finally:
        for p in pubs.values():
            p.undeclare()
        pub_session.close()
        for d in svc._decl:
            d.undeclare()
        repo.close()


def test_the_sweep_excuses_only_vehicles_whose_telemetry_its_own_inbox_shed(zenoh_client: Any,
                                                                           tmp_path: Path) -> None:
    """The service's ``shed_heard`` for the core's sweep: telemetry of a vehicle that its inbox dropped (full)
    counts as heard, for that vehicle only and only for telemetry; the stale alert of the other comes, and the
    excuse is exported in ``tod_detector_shed_stale_excused_total``."""
    class Sample:
        def __init__(self, key: str) -> None:
            self.key_expr, self.payload = key, self

        def __len__(self) -> int:
            return 1

        def to_bytes(self) -> bytes:
            return b"x"

    reg = CollectorRegistry()
    repo = SqliteAlertRepository(str(tmp_path / "a.sqlite"))
    svc = DetectorService(zenoh_client, DetectorCore(CoreConfig(max_vehicles=8, stale_after_s=0.2)), repo, reg,
                          queue_size=2)
    try:
        t0 = time.monotonic()
        for vid in ("talks", "silent"):
            for seq in range(10):
                svc.core.on_telemetry(vid, events.telemetry(tod_pb2.Telemetry(header=codec.header(vid, seq, seq / 10))),
                                      t0)
        tel = svc.inbox.callback(keys.TELEMETRY)
        cmd = svc.inbox.callback(keys.CMD_OPERATOR)
        for _ in range(3):  # the queue holds 2: the third is dropped, and so is every later one
            tel(Sample(keys.vehicle_key("talks", keys.TELEMETRY)))
        cmd(Sample(keys.vehicle_key("silent", keys.CMD_OPERATOR)))  # a command shed: not its telemetry
        assert svc._telemetry_shed("talks") and not svc._telemetry_shed("silent")
        time.sleep(0.25)  # stale_after_s since their last handled sample (shed_stale_max_s is 10 s)
        tel(Sample(keys.vehicle_key("talks", keys.TELEMETRY)))  # still shed within the interval
        stored = svc.sweep()
        assert [(a.vehicle_id, str(a.kind)) for a in stored] == [("silent", "integrity.stream_gap")]
        assert reg.get_sample_value("tod_detector_shed_stale_excused_total") == 1.0
    finally:
        repo.close()


def test_inbox_hands_its_drops_to_the_next_sample_of_the_key_and_bounds_the_keys() -> None:
    class Sample:
        def __init__(self, key: str) -> None:
            self.key_expr, self.payload = key, self

        def to_bytes(self) -> bytes:
            return b"x"

    overflow: list[str] = []
    inbox = Inbox(maxsize=2, on_overflow=overflow.append, max_drop_keys=2)
    cb = inbox.callback("s")
    for key in ("a", "a", "a", "b", "a", "c", "d", "c"):
        cb(Sample(key))
    assert overflow == ["s"] * 6 and inbox.drops_unattributed == 3  # c, d, c: beyond the 2 keys remembered
    assert inbox.pending_drops("a") == 2 and inbox.pending_drops("b") == 1 and inbox.pending_drops("c") == 0
    assert [(i.key, i.dropped_before) for i in (inbox.get(0.1), inbox.get(0.1))] == [("a", 0), ("a", 0)]
    cb(Sample("a"))
    cb(Sample("b"))
    got = [(i.key, i.dropped_before) for i in (inbox.get(0.1), inbox.get(0.1))]
    assert got == [("a", 2), ("b", 1)] and inbox.pending_drops("a") == 0 and inbox.get(0.01) is None
    # when the drops were: still known once handed over (an echo may name a shed command queued later)
    now = time.time_ns()
    assert inbox.dropped_since("c", now - 10**9) and not inbox.dropped_since("c", now + 10**9)
    assert inbox.dropped_since("d", now - 10**9) and not inbox.dropped_since("never", 0)
    assert not inbox.dropped_since("a", 0)  # bounded like the pending counts: only the 2 keys that dropped last



# -- metrics per batch ------------------------------------------------------------------------------------

def _samples(reg: CollectorRegistry) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    return {(s.name, tuple(sorted(s.labels.items()))): s.value for m in reg.collect() for s in m.samples
            if not s.name.endswith("_created")}


@settings(max_examples=100, deadline=None)
@given(st.lists(st.one_of(st.sampled_from(LAG_BUCKETS), st.floats(-1.0, 5.0), st.just(0.0)), max_size=60))
def test_observe_many_is_one_observe_per_value(values: list[float]) -> None:
    """Buckets and count exactly those of one observe per value (the bounds themselves, below and above them);
    the sum the same up to rounding."""
    one, many = CollectorRegistry(), CollectorRegistry()
    h1 = Histogram("tod_test_lag_seconds", "x", buckets=LAG_BUCKETS, registry=one)
    h2 = Histogram("tod_test_lag_seconds", "x", buckets=LAG_BUCKETS, registry=many)
    for v in values:
        h1.observe(v)
    observe_many(h2, values)
    a, b = _samples(one), _samples(many)
    assert a.keys() == b.keys()
    for k, v in a.items():
        assert (b[k] == pytest.approx(v, abs=1e-9)) if k[0].endswith("_sum") else b[k] == v, k


def test_a_batch_counts_what_one_message_at_a_time_counts(zenoh_client: Any, tmp_path: Path) -> None:
    """The same messages (accepted, malformed, a bad vehicle key, a wire gap) handled in one batch and one by
    one: the same alerts and the same message counts and histogram counts."""
    vid = "van-b"
    items = [Received(keys.TELEMETRY, keys.vehicle_key(vid, keys.TELEMETRY), _tel(vid, k, k).SerializeToString(),
                      time.time_ns()) for k in (1, 2, 3, 6, 7)]
    items += [Received(keys.CMD_OPERATOR, keys.vehicle_key(vid, keys.CMD_OPERATOR),
                       _cmd(vid, k).SerializeToString(), time.time_ns()) for k in (1, 2, 4)]
    items += [Received(keys.TELEMETRY, keys.vehicle_key(vid, keys.TELEMETRY), b"\xff garbage", time.time_ns()),
              Received(keys.TELEMETRY, "tod/../telemetry", b"", time.time_ns())]
    got = []
    for batched in (False, True):
        reg = CollectorRegistry()
        repo = SqliteAlertRepository(str(tmp_path / f"{batched}.sqlite"))
        svc = DetectorService(zenoh_client, DetectorCore(CoreConfig(max_vehicles=8, stale_after_s=300.0)), repo,
                              reg)
        alerts = svc.handle_batch(items) if batched else [a for i in items for a in svc.handle(i)]
        s = _samples(reg)
        got.append((sorted((str(a.kind), a.evidence.get("stream"), a.evidence.get("missing")) for a in alerts),
                    {k: v for k, v in s.items() if k[0].startswith("tod_detector_messages_total")},
                    s[("tod_detector_ingest_lag_seconds_count", ())], s[("tod_detector_processing_seconds_count", ())],
                    s[("tod_detector_vehicles", ())]))
        repo.close()
    assert got[0] == got[1]
    alerts, counts, lags, processed, vehicles = got[1]
    assert alerts == [("integrity.stream_gap", "cmd/operator", 1), ("integrity.stream_gap", "telemetry", 2)]
    assert counts[("tod_detector_messages_total", (("result", "accepted"), ("stream", "telemetry")))] == 5
    assert counts[("tod_detector_messages_total", (("result", "rejected"), ("stream", "telemetry")))] == 2
    assert lags == 8 and processed == 8 and vehicles == 1


def test_every_alert_kind_and_rejection_reason_is_a_series_at_zero_from_the_start() -> None:
    """rate() and the alerting rules see a kind's first alert and a reason's first rejection (a series born at its
    first event has no earlier sample to take a difference from)."""
    from prometheus_client import generate_latest

    from tod_detector.model import AlertKind, AlertStatus
    from tod_detector.service import REJECT_REASONS, Metrics

    registry = CollectorRegistry()
    Metrics(registry)
    text = generate_latest(registry).decode()
    for kind in AlertKind:
        for status in AlertStatus:
            assert f'tod_detector_alerts_total{{kind="{kind}",status="{status}"}} 0.0' in text, (kind, status)
    for reason in REJECT_REASONS:
        assert f'tod_detector_rejected_messages_total{{reason="{reason}"}} 0.0' in text, reason
    assert {"auth", "overflow", "too_many_vehicles", "malformed"} <= set(REJECT_REASONS)


def test_vehicles_tokens_are_discovered_on_the_discovery_session_and_its_link_counts_for_readiness(
        zenoh_endpoint: str, zenoh_client: Any, tmp_path: Path) -> None:
    """The liveliness subscriber lives on ``discovery`` (a session of its own in the detector: a session with it
    matches every sample it receives against the fleet's tokens, ``python -m tod_lab.bench_subscribers``): a
    vehicle's token appears and goes through it, and readiness needs its link too."""
    from tod_detector.service import ALIVE, ALIVE_GONE

    repo = SqliteAlertRepository(str(tmp_path / "d.sqlite"))
    discovery = zenoh.open(make_config("client", connect=[zenoh_endpoint]))
    van = zenoh.open(make_config("client", connect=[zenoh_endpoint]))
    try:
        svc = DetectorService(zenoh_client, DetectorCore(CoreConfig(max_vehicles=8)), repo, CollectorRegistry(),
                              discovery=discovery)
        svc.declare()
        token = van.liveliness().declare_token(keys.alive_key("van-t"))
        got: list[tuple[str, str]] = []
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and len(got) < 2:
            got += [(r.stream, r.key) for r in svc.inbox.get_batch(16, 0.2)]
            if len(got) == 1:
                token.undeclare()
        assert got == [(ALIVE, keys.alive_key("van-t")), (ALIVE_GONE, keys.alive_key("van-t"))], got
        assert svc.readiness()["zenoh"]
        discovery.close()
        assert not svc.readiness()["zenoh"]  # the tokens' session is down: not ready
    finally:
        van.close()
        repo.close()
