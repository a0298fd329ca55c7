"""The driver on grades: it pulls away uphill however long the van refuses to move, and it holds
a firm brake when stopping at the route end however slowly the van still rolls (downhill).

Both were once missing: on the adverse plant (6 % grades) vans stood at their start for a minute
and a half with 10 % accelerator, and crept past the route end at 1.2 m/s on 5 % brake, then
re-planned and drove off: route false alarms that were the driver's, not an attack's.
"""

from __future__ import annotations

import math

import numpy as np

from tod_operator_sim.cli import load_mission, shipped_mission_paths
from tod_operator_sim.driver import Driver, DriverStyle, Observation
from tod_operator_sim.mission import Mission
from tod_operator_sim.planner import start_pose

DT = 0.1


def _mission() -> Mission:
    return load_mission(shipped_mission_paths()[0])


def test_the_accelerator_rises_while_the_van_does_not_move_and_relaxes_once_it_does() -> None:
    m = _mission()
    d = Driver(m, m.grid, DriverStyle(), np.random.default_rng(0))
    x, y, h = start_pose(m.grid, m.route_nodes)
    pedal = [d.observe(Observation(k * DT, x, y, h, 0.0)).accel_pct for k in range(60)]  # stuck for 6 s
    assert pedal[0] > 0.0  # it pulls away at once (the plan ahead of a standing van is not 0)
    assert pedal[-1] >= pedal[0] + 0.8 * Driver.launch_max_pct  # and presses further, up to the cap
    assert max(pedal) <= 100.0
    # moving at last: the extra pedal decays; within ~4 s the driver presses as one who was never stuck
    fresh = Driver(m, m.grid, DriverStyle(), np.random.default_rng(0))
    fresh.observe(Observation(0.0, x, y, h, 0.0))

    def moving(drv: Driver) -> list[float]:
        return [drv.observe(Observation(6.0 + k * DT, x + 2.0 * k * DT * math.cos(h), y + 2.0 * k * DT * math.sin(h),
                                        h, 2.0)).accel_pct for k in range(1, 40)]

    was_stuck, never = moving(d), moving(fresh)
    assert was_stuck[0] > never[0] + 0.5 * Driver.launch_max_pct
    assert abs(was_stuck[-1] - never[-1]) < 0.1 * Driver.launch_max_pct

def test_stopping_at_the_route_end_brakes_firmly_even_while_creeping() -> None:
    m = _mission()
    d = Driver(m, m.grid, DriverStyle(), np.random.default_rng(0))
    ex, ey = d.path.point_at(d.path.length - 1.0)
    hx = float(d.path.heading[-1])
    # the van reached the end region and creeps at 1.2 m/s (a downhill the old 5 % brake could not stop)
    d._s = d.path.length - 1.0  # the driver has followed its path this far
    for k in range(20):
        c = d.observe(Observation(k * DT, ex, ey, hx, 1.2))
        assert c.accel_pct == 0.0
    assert c.brake_pct >= Driver.stop_brake_pct
