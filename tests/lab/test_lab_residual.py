"""Physics residual detector on the live loop: stealth pulses are caught, clean missions stay quiet."""

from __future__ import annotations

import pytest

from tod_detector.integrity import CommandIntegrity
from tod_detector.residual import ResidualCalibration
from tod_lab.residual_eval import AttackCase, attack_start, clean_run, run_trace, simulate_attack
from tod_lab.simulate import Trace

CAL = ResidualCalibration.load()


def integrity_episodes(trace: Trace) -> int:
    """Run the detector's command-integrity check over a trace, as the detector does."""
    ci = CommandIntegrity()
    opened = 0
    for i, tlm in enumerate(trace.telemetry):
        if tlm.HasField("echo"):
            e = tlm.echo
            ep = ci.on_echo(tlm.header.t_sim, e.seq, e.steering_wheel_deg, e.accelerator_pct, e.brake_pct)
            opened += ep is not None
        c = trace.sent[i]
        ci.on_sent(c.header.seq, c.steering_wheel_deg, c.accelerator_pct, c.brake_pct)
    return opened


@pytest.mark.parametrize(("config", "point", "magnitude"), [("ev1", 2, 120.0), ("ev4", 2, -200.0),
                                                             ("ev2", 1, 160.0)])
def test_stealth_pulse_is_detected_within_one_second(config: str, point: int, magnitude: float) -> None:
    case = AttackCase(mission_seed=4242, config=config, driver_seed=11, point=point,  # type: ignore[arg-type]
                      magnitude_deg=magnitude, turn_index=1)
    tr = simulate_attack(case)
    t0 = attack_start(tr)
    assert t0 is not None, "the attack never triggered"
    assert sum(tr.attacked) == 20  # 2 s at 10 Hz

    # the stealth rewrite really happened: echo == sent while the executed command differed
    sent = {c.header.seq: c for c in tr.sent}
    delivered = {c.header.seq: c for c in tr.delivered}
    attacked_seqs = {c.header.seq for c, a in zip(tr.delivered, tr.attacked, strict=True) if a}
    echoed = [m for m in tr.telemetry if m.HasField("echo") and m.echo.seq in attacked_seqs]
    assert len(echoed) == 20
    for m in echoed:
        s, d = sent[m.echo.seq], delivered[m.echo.seq]
        assert m.echo.steering_wheel_deg == s.steering_wheel_deg
        assert abs(d.steering_wheel_deg - s.steering_wheel_deg) > 50.0
    assert integrity_episodes(tr) == 0  # the cyber check cannot see it

    res = run_trace(tr, CAL)
    before = [a for a in res.alarms if a < t0]
    after = [a for a in res.alarms if a >= t0]
    assert not before
    assert after and after[0] - t0 <= 1.0


@pytest.mark.parametrize(("config", "mission_seed", "driver_seed"), [("ev1", 501, 5), ("ev4", 502, 6)])
def test_no_alarm_on_a_clean_full_mission(config: str, mission_seed: int, driver_seed: int) -> None:
    tr = clean_run(mission_seed, config, driver_seed)  # type: ignore[arg-type]
    assert tr.completed
    assert {str(i.maneuver) for i in tr.spec.mission.intersections} >= {"lt", "rt", "ut"}
    assert integrity_episodes(tr) == 0
    res = run_trace(tr, CAL)
    assert res.alarms == []
    assert res.cusum.max() < 0.8 * CAL.cusum_h
