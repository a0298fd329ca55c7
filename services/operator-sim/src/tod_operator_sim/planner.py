"""Route planning on the grid and the smooth reference path a driver follows (pure).

* :func:`shortest_path` / :func:`rejoin_route`: Dijkstra over ``(node, came_from)``
  states so that turns can be priced and U-turns banned (they are allowed only when
  nothing else reaches the goal). Closed edges are never used.
* :func:`build_reference_path`: the geometry actually driven. Vehicles keep right:
  straights run on the lane ``lane_offset_m`` right of the centre-line; a left or
  right turn is a 90 degree arc (``turn_radius_m``) joining the two lanes; a U-turn
  is a "light bulb" loop centred on the node (swing out right a little, a tight left
  loop of ``uturn_radius_m`` near steering lock, swing back right onto the opposite
  lane). Every point carries a target speed from a :class:`SpeedPlan`.
"""

from __future__ import annotations

import heapq
import itertools
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tod_common.maneuver import Maneuver
from tod_operator_sim.grid import Edge, GridSpec, Node, direction, edge_key, maneuver_at

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: Extra cost (metres-equivalent) of each maneuver in route search.
TURN_COST_M: dict[Maneuver, float] = {
    Maneuver.STRAIGHT: 0.0,
    Maneuver.RIGHT: 10.0,
    Maneuver.LEFT: 20.0,
    Maneuver.UTURN: 400.0,
}


#: Cost of skipping one route node when rejoining, in blocks of driving.
SKIP_COST_BLOCKS = 1.0


class PlanningError(ValueError):
    """No route satisfies the constraints (e.g. the goal is cut off by closures)."""


# --------------------------------------------------------------------------- search

State = tuple[Node, Node | None]  # (node, the node we came from)


def _search(
    grid: GridSpec, start: Node, prev: Node | None, closed: frozenset[Edge], allow_uturn: bool
) -> dict[State, tuple[float, State | None]]:
    """Dijkstra from ``(start, prev)``; returns best cost and parent per reached state."""
    s0: State = (start, prev)
    best: dict[State, tuple[float, State | None]] = {s0: (0.0, None)}
    heap: list[tuple[float, int, State]] = [(0.0, 0, s0)]
    tie = 1
    done: set[State] = set()
    while heap:
        cost, _, st = heapq.heappop(heap)
        if st in done:
            continue
        done.add(st)
        node, came = st
        for nb in grid.neighbours(node):
            if edge_key(node, nb) in closed:
                continue
            extra = 0.0
            if came is not None:
                m = maneuver_at(came, node, nb)
                if m is Maneuver.UTURN and not allow_uturn:
                    continue
                extra = TURN_COST_M[m]
            ns: State = (nb, node)
            nc = cost + grid.block_m + extra
            if ns not in best or nc < best[ns][0]:
                best[ns] = (nc, st)
                heapq.heappush(heap, (nc, tie, ns))
                tie += 1
    return best


def _reconstruct(best: dict[State, tuple[float, State | None]], goal: State) -> list[Node]:
    out: list[Node] = []
    st: State | None = goal
    while st is not None:
        out.append(st[0])
        st = best[st][1]
    out.reverse()
    return out


def shortest_path(
    grid: GridSpec,
    start: Node,
    goal: Node,
    prev: Node | None = None,
    closed: Iterable[Edge] = (),
) -> list[Node] | None:
    """Cheapest node sequence from ``start`` (entered from ``prev``, if given) to ``goal``.

    Closed edges (either orientation) are never used; U-turns (including turning back
    towards ``prev`` at the start) only if no path exists without one. ``None`` when
    the goal is unreachable.
    """
    if not grid.contains(start) or not grid.contains(goal):
        raise ValueError("start and goal must be grid nodes")
    cl = frozenset(edge_key(a, b) for a, b in closed)
    for allow_u in (False, True):
        best = _search(grid, start, prev, cl, allow_u)
        goals = [(c, st) for st, (c, _) in best.items() if st[0] == goal]
        if goals:
            return _reconstruct(best, min(goals)[1])
    return None


def rejoin_route(
    grid: GridSpec,
    prev: Node | None,
    start: Node,
    route: Sequence[Node],
    next_index: int,
    closed: Iterable[Edge] = (),
) -> tuple[list[Node], list[int | None]]:
    """Plan from ``start`` (entered from ``prev``) back onto ``route`` and along it to the end.

    The plan joins the route at the remaining route node (index >= ``next_index``) that
    minimises the way there plus one block per route node skipped (the earliest such node
    on ties), reached without a closed edge and without a U-turn
    (U-turns only when nothing else works), then follows the route; a closed route edge further on
    triggers another detour from there. Route nodes in between are skipped.

    Returns the node sequence (starting with ``start``) and, per node, the route index
    it stands for (``None`` for detour nodes).
    """
    if not route:
        raise ValueError("empty route")
    cl = frozenset(edge_key(a, b) for a, b in closed)
    last = len(route) - 1
    nodes: list[Node] = [start]
    idx: list[int | None] = [None]
    cur_prev, cur, r0 = prev, start, max(next_index, 0)
    while True:
        if r0 > last:
            return nodes, idx  # nothing left to rejoin: the plan ends here
        found: tuple[list[Node], int] | None = None
        for allow_u in (False, True):
            best = _search(grid, cur, cur_prev, cl, allow_u)
            # the rejoin node minimising the way there, the maneuver on arrival and one block
            # per route node skipped (a delivery route is not to be cut short; earliest on ties)
            choice: tuple[float, int, State] | None = None
            for r in range(r0, last + 1):
                for st, (c, _) in best.items():
                    if st[0] != route[r] or (r < last and st[1] == route[r + 1]):
                        continue
                    arrive = 0.0
                    if r < last and st[1] is not None:
                        arrive = TURN_COST_M[maneuver_at(st[1], route[r], route[r + 1])]
                    total = c + arrive + SKIP_COST_BLOCKS * grid.block_m * (r - r0)
                    if choice is None or total < choice[0] - 1e-9:
                        choice = (total, r, st)
            if choice is not None:
                found = (_reconstruct(best, choice[2]), choice[1])
                break
        if found is None:
            raise PlanningError(f"no route from {start} back to the mission route")
        path, r = found
        for n in path[1:]:
            nodes.append(n)
            idx.append(None)
        idx[-1] = r
        q = r
        while q < last and edge_key(route[q], route[q + 1]) not in cl:
            nodes.append(route[q + 1])
            idx.append(q + 1)
            q += 1
        if q == last:
            return nodes, idx
        cur_prev = nodes[-2] if len(nodes) >= 2 else cur_prev
        cur, r0 = route[q], q + 1


# --------------------------------------------------------------------------- geometry


@dataclass(frozen=True, slots=True)
class SpeedPlan:
    """Target speeds (m/s) and comfortable longitudinal accelerations (m/s^2)."""

    cruise_mps: float = 35.0 / 3.6
    turn_mps: float = 15.0 / 3.6
    uturn_mps: float = 7.0 / 3.6
    decel_mps2: float = 1.7
    accel_mps2: float = 1.4

    def __post_init__(self) -> None:
        for name in ("cruise_mps", "turn_mps", "uturn_mps", "decel_mps2", "accel_mps2"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"{name} must be positive and finite")


@dataclass(frozen=True, slots=True)
class PathGeometry:
    lane_offset_m: float = 2.0
    turn_radius_m: float = 10.0
    uturn_radius_m: float = 6.0
    uturn_swing_radius_m: float = 15.0
    ds_m: float = 0.5


@dataclass(frozen=True, slots=True)
class _Piece:
    length: float
    curvature: float
    v_limit: float
    node_index: int


def _uturn_beta(g: PathGeometry) -> float:
    c = (g.lane_offset_m + g.uturn_swing_radius_m) / (g.uturn_radius_m + g.uturn_swing_radius_m)
    if not 0.0 < c <= 1.0:
        raise ValueError("U-turn radius too small for the lane offset")
    return math.acos(c)


def _node_pieces(m: Maneuver, k: int, g: PathGeometry, sp: SpeedPlan) -> tuple[float, float, list[_Piece]]:
    """(distance consumed before the node, after the node, pieces) for a maneuver."""
    w, r = g.lane_offset_m, g.turn_radius_m
    if m is Maneuver.STRAIGHT:
        return 0.0, 0.0, []
    if m is Maneuver.LEFT:
        return r - w, r - w, [_Piece(r * math.pi / 2.0, 1.0 / r, sp.turn_mps, k)]
    if m is Maneuver.RIGHT:
        return r + w, r + w, [_Piece(r * math.pi / 2.0, -1.0 / r, sp.turn_mps, k)]
    ru, rs = g.uturn_radius_m, g.uturn_swing_radius_m
    beta = _uturn_beta(g)
    e = (ru + rs) * math.sin(beta)
    v = sp.uturn_mps
    return (
        e,
        e,
        [
            _Piece(rs * beta, -1.0 / rs, v, k),
            _Piece(ru * (math.pi + 2.0 * beta), 1.0 / ru, v, k),
            _Piece(rs * beta, -1.0 / rs, v, k),
        ],
    )


@dataclass(frozen=True)
class Projection:
    s: float
    index: int
    cte: float  # signed cross-track error, m (positive = vehicle left of the path)
    heading: float  # path heading at the projection, rad


@dataclass(frozen=True)
class ReferencePath:
    """A densely sampled path with target speeds.

    ``node_index[p]`` is the index (into ``nodes``) of the node point ``p`` approaches or
    turns at; ``node_s[k]`` is the arc length at the centre of node ``k``'s maneuver
    (where it counts as passed), ``node_entry_s[k]`` where its maneuver begins.
    """

    x: FloatArray
    y: FloatArray
    heading: FloatArray
    curvature: FloatArray
    v_target: FloatArray
    s: FloatArray
    node_index: IntArray
    nodes: tuple[Node, ...]
    maneuvers: tuple[Maneuver | None, ...]
    node_s: tuple[float, ...]
    node_entry_s: tuple[float, ...]

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def _index_range(self, s_lo: float, s_hi: float) -> tuple[int, int]:
        lo = int(np.searchsorted(self.s, s_lo, side="left"))
        hi = int(np.searchsorted(self.s, s_hi, side="right"))
        lo = min(max(lo - 1, 0), len(self.s) - 1)
        hi = min(max(hi, lo + 1), len(self.s))
        return lo, hi

    def project(self, x: float, y: float, s_lo: float = 0.0, s_hi: float = math.inf) -> Projection:
        """Nearest point of the path (restricted to arc lengths [s_lo, s_hi])."""
        lo, hi = self._index_range(s_lo, s_hi)
        d2 = (self.x[lo:hi] - x) ** 2 + (self.y[lo:hi] - y) ** 2
        i = lo + int(np.argmin(d2))
        # refine on the neighbouring segments
        best = (float(self.s[i]), i, math.sqrt(float(d2[i - lo])))
        for a in (i - 1, i):
            if a < 0 or a + 1 >= len(self.s):
                continue
            ax, ay = float(self.x[a]), float(self.y[a])
            dx, dy = float(self.x[a + 1]) - ax, float(self.y[a + 1]) - ay
            den = dx * dx + dy * dy
            if den <= 0.0:
                continue
            t = min(max(((x - ax) * dx + (y - ay) * dy) / den, 0.0), 1.0)
            d = math.hypot(x - (ax + t * dx), y - (ay + t * dy))
            if d < best[2]:
                s = float(self.s[a]) + t * (float(self.s[a + 1]) - float(self.s[a]))
                best = (s, a if t < 0.5 else a + 1, d)
        s, j, dist = best
        h = float(self.heading[j])
        side = -(x - float(self.x[j])) * math.sin(h) + (y - float(self.y[j])) * math.cos(h)
        return Projection(s=s, index=j, cte=math.copysign(dist, side), heading=h)

    def point_at(self, s: float) -> tuple[float, float]:
        s = min(max(s, 0.0), self.length)
        return float(np.interp(s, self.s, self.x)), float(np.interp(s, self.s, self.y))

    def v_at(self, s: float) -> float:
        return float(np.interp(min(max(s, 0.0), self.length), self.s, self.v_target))

    def min_v_between(self, s_lo: float, s_hi: float) -> float:
        lo, hi = self._index_range(s_lo, s_hi)
        return float(np.min(self.v_target[lo:hi]))

    def travel_time_to(self, s: float) -> float:
        """Time to drive from the start to arc length ``s`` following ``v_target``."""
        t = _cumulative_time(self.s, self.v_target)
        return float(np.interp(min(max(s, 0.0), self.length), self.s, t))


def _cumulative_time(s: FloatArray, v: FloatArray) -> FloatArray:
    ds = np.diff(s)
    vm = np.maximum(0.5 * (v[1:] + v[:-1]), 0.3)
    return np.concatenate([[0.0], np.cumsum(ds / vm)])


def start_pose(grid: GridSpec, nodes: Sequence[Node], g: PathGeometry | None = None) -> tuple[float, float, float]:
    """(x, y, heading) at the start of the reference path: right lane of the first edge."""
    g = g or PathGeometry()
    d = direction(nodes[0], nodes[1])
    x0, y0 = grid.xy(nodes[0])
    return x0 + g.lane_offset_m * d[1], y0 - g.lane_offset_m * d[0], math.atan2(d[1], d[0])


def build_reference_path(
    grid: GridSpec,
    nodes: Sequence[Node],
    speed: SpeedPlan | None = None,
    geometry: PathGeometry | None = None,
    v_start: float | None = 0.0,
) -> ReferencePath:
    """Sample the lane-keeping path through ``nodes`` (a connected node sequence).

    The path starts on the right lane level with ``nodes[0]`` and ends (stopped) level
    with ``nodes[-1]``. ``v_start`` limits the speed at the start (``0`` = from rest,
    ``None`` = already rolling, no limit).
    """
    sp = speed or SpeedPlan()
    g = geometry or PathGeometry()
    if len(nodes) < 2:
        raise ValueError("a path needs at least two nodes")
    for a, b in itertools.pairwise(nodes):
        if not grid.is_edge(a, b):
            raise ValueError(f"{a} -> {b} is not a street of the grid")
    n = len(nodes)
    mans: list[Maneuver | None] = [None] * n
    e_in = [0.0] * n
    e_out = [0.0] * n
    node_pieces: list[list[_Piece]] = [[] for _ in range(n)]
    for k in range(1, n - 1):
        m = maneuver_at(nodes[k - 1], nodes[k], nodes[k + 1])
        mans[k] = m
        e_in[k], e_out[k], node_pieces[k] = _node_pieces(m, k, g, sp)
    pieces: list[_Piece] = []
    centre_piece: list[tuple[int, int]] = []  # (k, index of first piece of node k)
    for k in range(n - 1):
        straight = grid.block_m - e_out[k] - e_in[k + 1]
        if straight < 0.0:
            raise ValueError("blocks too short for the turn geometry")
        pieces.append(_Piece(straight, 0.0, sp.cruise_mps, k + 1))
        if k + 1 < n - 1:
            centre_piece.append((k + 1, len(pieces)))
            pieces.extend(node_pieces[k + 1])

    x0, y0, h0 = start_pose(grid, nodes, g)
    xs, ys, hs, ks, vs, ss, ni = [x0], [y0], [h0], [0.0], [sp.cruise_mps], [0.0], [1]
    piece_start_s: list[float] = []
    x, y, h, s = x0, y0, h0, 0.0
    for p in pieces:
        piece_start_s.append(s)
        m_steps = max(1, math.ceil(p.length / g.ds_m))
        for i in range(1, m_steps + 1):
            ell = p.length * i / m_steps
            if abs(p.curvature) < 1e-12:
                px, py, ph = x + ell * math.cos(h), y + ell * math.sin(h), h
            else:
                ph = h + p.curvature * ell
                px = x + (math.sin(ph) - math.sin(h)) / p.curvature
                py = y - (math.cos(ph) - math.cos(h)) / p.curvature
            xs.append(px)
            ys.append(py)
            hs.append(ph)
            ks.append(p.curvature)
            vs.append(p.v_limit)
            ss.append(s + ell)
            ni.append(p.node_index)
        if abs(p.curvature) < 1e-12:
            x, y = x + p.length * math.cos(h), y + p.length * math.sin(h)
        else:
            nh = h + p.curvature * p.length
            x = x + (math.sin(nh) - math.sin(h)) / p.curvature
            y = y - (math.cos(nh) - math.cos(h)) / p.curvature
            h = nh
        s += p.length
    piece_start_s.append(s)

    node_s = [0.0] * n
    node_entry = [0.0] * n
    for k, first in centre_piece:
        cnt = len(node_pieces[k])
        start_s = piece_start_s[first]
        end_s = piece_start_s[first + cnt]
        node_entry[k] = start_s
        node_s[k] = 0.5 * (start_s + end_s)
    node_s[-1] = node_entry[-1] = s

    v = np.asarray(vs, dtype=np.float64)
    sa = np.asarray(ss, dtype=np.float64)
    # heading continuity: wrap to (-pi, pi]
    ha = np.asarray(hs, dtype=np.float64)
    ha = np.arctan2(np.sin(ha), np.cos(ha))
    v[-1] = 0.0
    for i in range(len(v) - 2, -1, -1):  # decelerate ahead of slow sections and the stop
        v[i] = min(v[i], math.sqrt(v[i + 1] ** 2 + 2.0 * sp.decel_mps2 * (sa[i + 1] - sa[i])))
    if v_start is not None:
        v[0] = min(v[0], max(v_start, 0.0))
    for i in range(1, len(v)):  # accelerate after them
        v[i] = min(v[i], math.sqrt(v[i - 1] ** 2 + 2.0 * sp.accel_mps2 * (sa[i] - sa[i - 1])))
    return ReferencePath(
        x=np.asarray(xs, dtype=np.float64),
        y=np.asarray(ys, dtype=np.float64),
        heading=ha,
        curvature=np.asarray(ks, dtype=np.float64),
        v_target=v,
        s=sa,
        node_index=np.asarray(ni, dtype=np.int64),
        nodes=tuple(nodes),
        maneuvers=tuple(mans),
        node_s=tuple(node_s),
        node_entry_s=tuple(node_entry),
    )
