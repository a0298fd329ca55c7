"""tod_lab.simulate: simulate(spec) unchanged by the fleet refactor (frozen fingerprints), simulate_fleet
(many lanes in one step loop: lane-own drivers, relays, attacks, plant draws and vehicle ids; a shared
world and noise generator; reproducible from (specs, batch_seed)), and open-loop playback."""

from __future__ import annotations

import dataclasses
import hashlib

import numpy as np
import pytest

from tod_lab.maneuvers import maneuver_spec
from tod_lab.simulate import SimSpec, Trace, recorded_commands, simulate, simulate_fleet
from tod_mitm_proxy.attacks import AttackSpec, Trigger
from tod_operator_sim.context import RoadClosure
from tod_operator_sim.mission import generate_mission
from tod_proto import tod_pb2


def fingerprint(tr: Trace) -> str:
    """Every byte a trace holds: telemetry, sent and delivered commands, flags, attack outcomes."""
    h = hashlib.sha256()
    for msgs in (tr.telemetry, tr.sent, tr.delivered):
        for m in msgs:
            h.update(m.SerializeToString())
    h.update(bytes(tr.attacked))
    h.update(bytes(tr.lost))
    h.update(bytes([tr.completed]))
    h.update(repr([(a.id, a.state, a.t_start, a.t_end, a.modified) for a in tr.attacks]).encode())
    return h.hexdigest()


def _pulse(t: float, eps: float, *, stealth: bool, vid: str = "sim-1") -> AttackSpec:
    return AttackSpec(id="a1", vehicle_id=vid, profile="pulse", magnitude_deg=eps,
                      trigger=Trigger(kind="at_time", t_sim=t), stealth=stealth)


def _frozen_specs() -> dict[str, SimSpec]:
    m2, m5 = generate_mission(2, "sim-1"), generate_mission(5, "sim-1")
    return {
        # nominal van, the failsafe through a link outage
        "nominal-outage": SimSpec(m2, "ev4", "sim-1", driver_seed=3, noise_seed=4, max_t_s=30.0,
                                  link_outages=((20.0, 23.0),)),
        # spread van of its own plant seed, a stealth pulse
        "spread-stealth-pulse": SimSpec(m5, "ev1", "sim-1", driver_seed=1, noise_seed=2, plant="spread",
                                        plant_seed=7, max_t_s=30.0, attacks=(_pulse(12.0, -150.0, stealth=True),)),
        # adverse van, another vehicle id (the attack's is replaced by the spec's), a sine
        "adverse-sine": SimSpec(m5, "ev2", "van-9", driver_seed=5, noise_seed=6, plant="adverse", max_t_s=25.0,
                                attacks=(AttackSpec(vehicle_id="x", profile="sine", magnitude_deg=40.0, period_s=1.5,
                                                    duration_s=4.0, trigger=Trigger(kind="at_time", t_sim=8.0)),)),
        # a maneuver sample that completes (stops tail_s after completion)
        "maneuver-ut-spread": dataclasses.replace(maneuver_spec(np.random.default_rng(11), "ut", "ev2"),
                                                  plant="spread", plant_seed=3),
    }


#: sha256 of simulate(spec) computed BEFORE simulate and simulate_fleet shared their lane code
#: (ticks, completed, attacked ticks, fingerprint). A deliberate change of the physics, the driver, the
#: relay or the wire format changes these: recompute them then, and say why in the commit. Last recomputed
#: for the driver's hill start and firm stop at the route end (the maneuver sample now completes 13 ticks sooner).
FROZEN = {
    "nominal-outage": (300, False, 0, "195a1578f0c02316714df38d700b04b78d259135dc58193b2c80250ce6e91497"),
    "spread-stealth-pulse": (300, False, 20, "01ff21f017bbf878017be6601706cf6c641d38ca15eef69bbe1d46be5f3502ba"),
    "adverse-sine": (250, False, 40, "ec96e9d85871c8f8dda4f38c9ce34f482c591e2383a8c20a90b49e1c527811c4"),
    "maneuver-ut-spread": (657, True, 0, "b6eee8e1ff48824c3929f9de26d576d8b6a33e1a9bb4029bd50c0df451cd4217"),
}


@pytest.mark.parametrize("name", sorted(FROZEN))
def test_simulate_still_produces_the_frozen_traces(name: str) -> None:
    tr = simulate(_frozen_specs()[name])
    assert (len(tr.telemetry), tr.completed, sum(tr.attacked), fingerprint(tr)) == FROZEN[name]


def test_a_fleet_of_one_seeded_like_its_spec_is_simulate() -> None:
    """The shared lane code: one lane, batch_seed = noise seed = plant seed gives simulate's trace exactly."""
    spec = _frozen_specs()["spread-stealth-pulse"]
    spec = dataclasses.replace(spec, plant_seed=None)
    (lane,) = simulate_fleet([spec], batch_seed=spec.noise_seed)
    assert fingerprint(lane) == fingerprint(simulate(spec))
    (other,) = simulate_fleet([spec], batch_seed=spec.noise_seed + 1)
    assert fingerprint(other) != fingerprint(lane)


def _fleet_specs() -> list[SimSpec]:
    m1, m3 = generate_mission(1, "sim-1"), generate_mission(3, "sim-1")
    return [
        SimSpec(m1, "ev2", "sim-1", driver_seed=1, plant="spread", plant_seed=1, max_t_s=20.0),
        # the same vehicle id, a pulse at t=10 s
        SimSpec(m3, "ev4", "sim-1", driver_seed=2, plant="spread", plant_seed=2, max_t_s=20.0,
                attacks=(_pulse(10.0, 120.0, stealth=False),)),
        # stops at 6 s while the others run on: its vehicle is left without commands in the loop
        SimSpec(m1, "ev1", "van-7", driver_seed=3, plant="adverse", plant_seed=3, max_t_s=6.0),
        # nominal van in a mixed fleet, completes its maneuver and stops tail_s later
        maneuver_spec(np.random.default_rng(5), "lt", "ev2", vehicle_id="van-8"),
    ]


def test_fleet_lanes_record_their_own_vehicle_commands_and_attacks() -> None:
    specs = _fleet_specs()
    calls: list[int] = []
    traces = simulate_fleet(specs, batch_seed=42, progress=lambda: calls.append(1))
    assert len(calls) == len(specs)
    assert [len(tr.telemetry) for tr in traces[:3]] == [200, 200, 60]
    assert traces[3].completed and not any(tr.completed for tr in traces[:3])
    done = traces[3]
    assert len(done.telemetry) < round(specs[3].max_t_s / 0.1)
    assert done.telemetry[-1].velocity_mps < 0.3
    for spec, tr in zip(specs, traces, strict=True):
        assert tr.spec is spec
        n = len(tr.telemetry)
        assert len(tr.sent) == len(tr.delivered) == len(tr.attacked) == len(tr.lost) == n
        ids = {m.header.vehicle_id for m in tr.telemetry} | {c.header.vehicle_id for c in [*tr.sent, *tr.delivered]}
        assert ids == {spec.vehicle_id}
        assert [m.header.seq for m in tr.sent] == list(range(n))
        assert np.allclose(tr.t, 0.1 * np.arange(1, n + 1))
        # no failsafe in recorded data (a lane that stopped early is not commanded any more, unrecorded)
        assert all(m.health == tod_pb2.HEALTH_STATUS_OK for m in tr.telemetry)
        assert all(m.config == {"ev1": 1, "ev2": 2, "ev4": 4}[spec.config] for m in tr.telemetry)
    # only the attacked lane is attacked: 2 s of +120 deg from t=10 s on
    for i, tr in enumerate(traces):
        sent = np.array([c.steering_wheel_deg for c in tr.sent])
        deliv = np.array([c.steering_wheel_deg for c in tr.delivered])
        att = np.array(tr.attacked)
        if i == 1:
            assert np.flatnonzero(att).tolist() == list(range(99, 119))
            assert np.allclose(deliv[att], sent[att] + 120.0) and np.array_equal(deliv[~att], sent[~att])
            assert [a.id for a in tr.attacks] == ["a1"] and tr.attacks[0].modified == 20
        else:
            assert not att.any() and np.array_equal(deliv, sent) and tr.attacks == []
    # the vehicles move on their own missions
    for tr in traces:
        assert max(m.velocity_mps for m in tr.telemetry) > 2.0


def test_a_fleet_is_reproducible_from_its_specs_and_batch_seed() -> None:
    specs = _fleet_specs()[:3]
    a = [fingerprint(tr) for tr in simulate_fleet(specs, batch_seed=7)]
    assert a == [fingerprint(tr) for tr in simulate_fleet(specs, batch_seed=7)]
    b = simulate_fleet(specs, batch_seed=8)
    assert all(x != fingerprint(y) for x, y in zip(a, b, strict=True))
    # the shared noise generator: the same lane in another batch sees other noise
    c = simulate_fleet(specs[:2], batch_seed=7)
    assert fingerprint(c[0]) != a[0]
    assert simulate_fleet([], batch_seed=0) == []


def test_fleet_lanes_share_one_command_timeout() -> None:
    specs = _fleet_specs()[:2]
    with pytest.raises(ValueError, match="command timeout"):
        simulate_fleet([specs[0], dataclasses.replace(specs[1], command_timeout_s=1.0)], batch_seed=0)


def test_playback_of_a_closed_loop_recording_reproduces_it_exactly() -> None:
    """Open loop fed the driver's own (float64) commands of a closed-loop run (a spread van): the same run, attack
    and stealth rewriting included, since the commands go through the relay and the vehicle's loop exactly as
    live."""
    base = dataclasses.replace(maneuver_spec(np.random.default_rng(5), "rt", "ev2"), plant="spread")
    for attacks in ((), (_pulse(20.0, -150.0, stealth=True),)):
        spec = dataclasses.replace(base, attacks=attacks)
        closed = simulate(spec)
        rec = recorded_commands([[c.steering_wheel_deg, c.accelerator_pct, c.brake_pct] for c in closed.sent])
        opened = simulate(dataclasses.replace(spec, playback=rec))
        assert len(opened.telemetry) == len(closed.telemetry)
        assert [m.SerializeToString() for m in opened.telemetry] == [m.SerializeToString() for m in closed.telemetry]
        assert [m.SerializeToString() for m in opened.delivered] == [m.SerializeToString() for m in closed.delivered]
        assert opened.attacked == closed.attacked and sum(opened.attacked) == (20 if attacks else 0)
        assert opened.completed == closed.completed
    # in a fleet too, and the trace ends with the recording (or max_t_s)
    short = dataclasses.replace(spec, playback=rec[:50])
    cut = dataclasses.replace(spec, playback=rec, max_t_s=3.0)
    a, b = simulate_fleet([short, cut], batch_seed=1)
    assert (len(a.telemetry), len(b.telemetry)) == (50, 30)
    assert [c.steering_wheel_deg for c in a.sent] == [c[0] for c in rec[:50]]
    assert not a.completed


def test_playback_validation() -> None:
    m = generate_mission(1, "sim-1")
    with pytest.raises(ValueError, match="at least one"):
        SimSpec(m, playback=())
    with pytest.raises(ValueError, match="steering_wheel_deg"):
        SimSpec(m, playback=((1.0, 2.0),))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="closures"):
        SimSpec(m, playback=((0.0, 0.0, 0.0),), closures=(RoadClosure("c1", (0, 0), (0, 1), 1.0),))
    with pytest.raises(ValueError, match="command array"):
        recorded_commands(np.zeros((4, 2)))
