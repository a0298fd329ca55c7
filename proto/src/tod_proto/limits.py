"""Bounds of the mission contract, shared by the publisher (operator-sim) and every receiver (detector).

One place, so an operator station never builds a mission that a detector refuses.
Documented in ``proto/README.md`` (Missions).
"""

from typing import Final

MISSION_MAX_ROUTE_POINTS: Final = 2_000
MISSION_MAX_INTERSECTIONS: Final = 2_000
MISSION_MAX_FEATURES: Final = 10_000  # features of any type
