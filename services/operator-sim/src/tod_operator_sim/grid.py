"""A synthetic Manhattan-style city grid (pure).

Nodes are intersections ``(i, j)`` located at ``(i * block_m, j * block_m)`` in local
ENU metres (x east, y north). Streets join 4-neighbours. Roads are two-way; a road
closure bans an undirected edge (both directions).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

from tod_common.maneuver import Maneuver

Node = tuple[int, int]
Edge = tuple[Node, Node]

#: Limits accepted for a grid (also used to validate missions received over the network).
MAX_NODES_PER_AXIS = 200
MIN_BLOCK_M = 20.0
MAX_BLOCK_M = 2_000.0


def edge_key(a: Node, b: Node) -> Edge:
    """Canonical (undirected) form of an edge: the smaller node first."""
    return (a, b) if a <= b else (b, a)


def direction(a: Node, b: Node) -> tuple[int, int]:
    """Unit grid step from ``a`` to the adjacent node ``b``."""
    di, dj = b[0] - a[0], b[1] - a[1]
    if abs(di) + abs(dj) != 1:
        raise ValueError(f"nodes {a} and {b} are not adjacent")
    return di, dj


def maneuver_at(prev: Node, node: Node, nxt: Node) -> Maneuver:
    """The maneuver at ``node`` when arriving from ``prev`` and leaving to ``nxt``."""
    d1 = direction(prev, node)
    d2 = direction(node, nxt)
    cross = d1[0] * d2[1] - d1[1] * d2[0]
    if cross > 0:
        return Maneuver.LEFT
    if cross < 0:
        return Maneuver.RIGHT
    return Maneuver.STRAIGHT if d1 == d2 else Maneuver.UTURN


@dataclass(frozen=True, slots=True)
class GridSpec:
    nx: int = 8
    ny: int = 8
    block_m: float = 120.0

    def __post_init__(self) -> None:
        for name, v in (("nx", self.nx), ("ny", self.ny)):
            if isinstance(v, bool) or not isinstance(v, int):
                raise ValueError(f"grid {name} must be an integer")
            if not 2 <= v <= MAX_NODES_PER_AXIS:
                raise ValueError(f"grid {name} must be in [2, {MAX_NODES_PER_AXIS}], got {v}")
        if isinstance(self.block_m, bool) or not isinstance(self.block_m, int | float):
            raise ValueError("grid block_m must be a number")
        if not (math.isfinite(self.block_m) and MIN_BLOCK_M <= self.block_m <= MAX_BLOCK_M):
            raise ValueError(f"grid block_m must be in [{MIN_BLOCK_M}, {MAX_BLOCK_M}] m, got {self.block_m}")

    def contains(self, node: Node) -> bool:
        return 0 <= node[0] < self.nx and 0 <= node[1] < self.ny

    def xy(self, node: Node) -> tuple[float, float]:
        return node[0] * self.block_m, node[1] * self.block_m

    def nodes(self) -> Iterator[Node]:
        for i in range(self.nx):
            for j in range(self.ny):
                yield (i, j)

    def neighbours(self, node: Node) -> list[Node]:
        i, j = node
        cand = [(i + 1, j), (i, j + 1), (i - 1, j), (i, j - 1)]
        return [n for n in cand if self.contains(n)]

    def edges(self) -> list[Edge]:
        """Every street segment once, in canonical form."""
        out: list[Edge] = []
        for n in self.nodes():
            for m in self.neighbours(n):
                if n < m:
                    out.append((n, m))
        return out

    def is_edge(self, a: Node, b: Node) -> bool:
        return self.contains(a) and self.contains(b) and abs(a[0] - b[0]) + abs(a[1] - b[1]) == 1

    def nearest_node(self, x: float, y: float) -> Node:
        i = min(max(round(x / self.block_m), 0), self.nx - 1)
        j = min(max(round(y / self.block_m), 0), self.ny - 1)
        return (int(i), int(j))

    def heading_to(self, x: float, y: float, heading: float, commit_m: float = 15.0) -> Edge:
        """``(prev, next)``: the street a vehicle at (x, y) with ``heading`` (rad, ENU) is on
        and the node it is driving towards.

        The heading is snapped to the nearest street direction. A node closer than
        ``commit_m`` ahead counts as already reached (the vehicle is in it), so the node
        after it is returned. Both nodes are inside the grid.
        """
        k = round(heading / (math.pi / 2.0)) % 4
        d = ((1, 0), (0, 1), (-1, 0), (0, -1))[k]
        u, v = x / self.block_m, y / self.block_m
        c = commit_m / self.block_m
        if d[0] != 0:
            j = min(max(round(v), 0), self.ny - 1)
            i = math.floor(u + c) + 1 if d[0] > 0 else math.ceil(u - c) - 1
            i = min(max(i, 0), self.nx - 1)
            nxt: Node = (i, j)
        else:
            i = min(max(round(u), 0), self.nx - 1)
            j = math.floor(v + c) + 1 if d[1] > 0 else math.ceil(v - c) - 1
            j = min(max(j, 0), self.ny - 1)
            nxt = (i, j)
        prev: Node = (nxt[0] - d[0], nxt[1] - d[1])
        if not self.contains(prev):
            # at the edge of the grid, heading out of it (e.g. pushed there by an attacker):
            # the street is the one from the edge node inwards, driven from next onwards
            ahead: Node = (nxt[0] + d[0], nxt[1] + d[1])
            prev, nxt = nxt, ahead if self.contains(ahead) else self.neighbours(nxt)[0]
        return prev, nxt

    def distance_to_street(self, x: float, y: float) -> float:
        """Distance from a point to the nearest street centre-line."""
        best = math.inf
        for a, b in self._edges_near(x, y):
            ax, ay = self.xy(a)
            bx, by = self.xy(b)
            best = min(best, _point_segment_distance(x, y, ax, ay, bx, by))
        return best

    def _edges_near(self, x: float, y: float) -> Iterable[Edge]:
        n = self.nearest_node(x, y)
        seen: set[Edge] = set()
        for m in [n, *self.neighbours(n)]:
            for k in self.neighbours(m):
                e = edge_key(m, k)
                if e not in seen:
                    seen.add(e)
                    yield e


def _point_segment_distance(px: float, py: float, ax: float, ay: float, bx: float, by: float) -> float:
    dx, dy = bx - ax, by - ay
    den = dx * dx + dy * dy
    t = 0.0 if den == 0.0 else min(max(((px - ax) * dx + (py - ay) * dy) / den, 0.0), 1.0)
    return math.hypot(px - (ax + t * dx), py - (ay + t * dy))
