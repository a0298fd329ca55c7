"""Per-stream sequence accounting: gaps, duplicates and reordering (pure)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class SeqTracker:
    """Tracks one stream's ``header.seq``; ``observe`` returns the number of missing messages."""

    last: int | None = None
    received: int = 0
    gaps: int = 0  # gap events
    missing: int = 0  # messages never seen
    out_of_order: int = 0

    def observe(self, seq: int) -> int:
        self.received += 1
        if self.last is None:
            self.last = seq
            return 0
        if seq <= self.last:
            self.out_of_order += 1
            return 0
        lost = seq - self.last - 1
        if lost > 0:
            self.gaps += 1
            self.missing += lost
        self.last = seq
        return lost
