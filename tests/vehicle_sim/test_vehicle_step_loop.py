"""The one vehicle step loop (tod_vehicle_sim.loop.StepLoop): commands in, telemetry out, with the
command-timeout failsafe, and the same loop in both of its uses (the vehicle-sim service and
tod_lab.simulate)."""

from __future__ import annotations

import numpy as np
import pytest

from tod_common.geo import GeoOrigin
from tod_lab import simulate as lab_simulate
from tod_operator_sim.mission import generate_mission
from tod_proto import codec, tod_pb2
from tod_vehicle_sim import service
from tod_vehicle_sim.loop import COMMAND_TIMEOUT_FAULT, FAILSAFE_BRAKE_PCT, StepLoop
from tod_vehicle_sim.plant import World, draw_vehicle

ORIGIN = GeoOrigin(lon=11.0, lat=48.0)


def _cmd(seq: int, sw: float = 20.0, acc: float = 30.0, brk: float = 0.0) -> tod_pb2.ControlCommand:
    return tod_pb2.ControlCommand(header=codec.header("van-1", seq, 0.0), steering_wheel_deg=sw,
                                  accelerator_pct=acc, brake_pct=brk)


def _loop(profile: str = "nominal") -> StepLoop:
    loop = StepLoop(command_timeout_s=0.5, noise_rng=np.random.default_rng(0), world=World(0))
    loop.join("van-1", "ev2", ORIGIN, 0.0, 0.0, 0.0, draw_vehicle("ev2", profile, 1))
    return loop


@pytest.mark.parametrize("profile", ["nominal", "adverse"])
def test_failsafe_brakes_after_the_timeout_and_releases_on_the_next_command(profile: str) -> None:
    loop = _loop(profile)
    (first,) = loop.tick()
    # before any command: standing, pedals released, healthy
    assert first.health == tod_pb2.HEALTH_STATUS_OK and first.brake_pct == 0.0 and not first.HasField("echo")
    for seq in range(30):  # 3 s of commands at 10 Hz
        assert loop.command(0, _cmd(seq))
        (msg,) = loop.tick()
        assert msg.health == tod_pb2.HEALTH_STATUS_OK and msg.accelerator_pct == 30.0
    assert not loop.command(0, _cmd(29))  # stale seq ignored
    v_moving = msg.velocity_mps
    assert v_moving > 1.0
    silent = [loop.tick()[0] for _ in range(30)]
    # 0.5 s of silence is tolerated, the next tick brakes: health DEGRADED with the fault, steering held
    ok, failsafe = silent[:5], silent[5:]
    assert all(m.health == tod_pb2.HEALTH_STATUS_OK for m in ok)
    assert all(m.health == tod_pb2.HEALTH_STATUS_DEGRADED and list(m.faults) == [COMMAND_TIMEOUT_FAULT]
               for m in failsafe)
    assert all(m.brake_pct == FAILSAFE_BRAKE_PCT and m.accelerator_pct == 0.0 for m in failsafe)
    assert all(m.echo.seq == 29 and m.echo.steering_wheel_deg == 20.0 for m in failsafe)
    assert loop.failsafe_count == 1
    assert failsafe[-1].velocity_mps < 0.3 < v_moving
    loop.command(0, _cmd(30))
    (back,) = loop.tick()
    assert back.health == tod_pb2.HEALTH_STATUS_OK and back.brake_pct == 0.0 and loop.failsafe_count == 0
    assert [m.header.seq for m in [first, *silent]] == [0, *range(31, 61)]
    assert back.header.t_sim == pytest.approx(6.2)


def test_the_service_and_the_lab_run_this_loop() -> None:
    assert service.StepLoop is StepLoop and lab_simulate.StepLoop is StepLoop


def test_the_lab_loop_has_the_failsafe_too() -> None:
    """A link outage in tod_lab.simulate: the vehicle brakes and reports it, like the live service."""
    m = generate_mission(2, "sim-1")
    spec = lab_simulate.SimSpec(m, "ev4", "sim-1", driver_seed=3, noise_seed=4, max_t_s=40.0,
                                link_outages=((20.0, 23.0),))
    tr = lab_simulate.simulate(spec)
    t = tr.t
    health = np.array([x.health for x in tr.telemetry])
    brake = np.array([x.brake_pct for x in tr.telemetry])
    assert np.array(tr.lost).sum() == 30
    # commands lost from t=20.0 on: the vehicle's last is the one of t=19.9; more than 0.5 s later (the tick
    # reporting t=20.6) it brakes, until the command of t=23.0 arrives (the tick reporting t=23.1 is healthy)
    deg = (t > 20.55) & (t < 23.05)
    assert deg.sum() == 25
    assert np.all(health[deg] == tod_pb2.HEALTH_STATUS_DEGRADED)
    assert np.all(brake[deg] == FAILSAFE_BRAKE_PCT)
    assert np.all(health[~deg] == tod_pb2.HEALTH_STATUS_OK)
    assert all(list(x.faults) == [COMMAND_TIMEOUT_FAULT] for x, d in zip(tr.telemetry, deg, strict=True) if d)
    # without the outage nothing of the kind
    clean = lab_simulate.simulate(lab_simulate.SimSpec(m, "ev4", "sim-1", driver_seed=3, noise_seed=4, max_t_s=40.0))
    assert all(x.health == tod_pb2.HEALTH_STATUS_OK for x in clean.telemetry)
    k = int(np.searchsorted(t, 20.0))
    assert [x.SerializeToString() for x in clean.telemetry[:k + 1]] == [
        x.SerializeToString() for x in tr.telemetry[:k + 1]]


def test_simulate_runs_every_plant_and_is_deterministic() -> None:
    m = generate_mission(5, "sim-1")
    runs = {}
    for plant in ("nominal", "spread", "adverse"):
        spec = lab_simulate.SimSpec(m, "ev1", "sim-1", driver_seed=1, noise_seed=2, plant=plant, max_t_s=30.0)
        a, b = lab_simulate.simulate(spec), lab_simulate.simulate(spec)
        assert [x.SerializeToString() for x in a.telemetry] == [x.SerializeToString() for x in b.telemetry]
        runs[plant] = np.array([[x.yaw_rate_radps, x.ay_mps2, x.velocity_mps] for x in a.telemetry])
    assert not np.array_equal(runs["nominal"][:100], runs["spread"][:100])
    assert not np.array_equal(runs["spread"][:100], runs["adverse"][:100])
    other = lab_simulate.simulate(lab_simulate.SimSpec(m, "ev1", "sim-1", driver_seed=1, noise_seed=2, plant="spread",
                                                       plant_seed=99, max_t_s=30.0))
    assert not np.array_equal(runs["spread"][:100], np.array(
        [[x.yaw_rate_radps, x.ay_mps2, x.velocity_mps] for x in other.telemetry])[:100])
    with pytest.raises(ValueError, match="unknown plant profile"):
        lab_simulate.SimSpec(m, plant="icy")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="unknown driver profile"):
        lab_simulate.SimSpec(m, driver_profile="sleepy")  # type: ignore[arg-type]
