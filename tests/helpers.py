"""Small helpers shared by the tests (importable as ``helpers``: pytest puts ``tests/`` on ``sys.path``)."""

from __future__ import annotations

import time
from collections.abc import Callable


def wait_until(cond: Callable[[], bool], timeout: float = 30.0, interval: float = 0.02) -> bool:
    """Poll ``cond`` until it holds (True) or ``timeout`` seconds pass (its last value). A wait, never a timing
    assertion: it returns as soon as the condition holds, the timeout only bounds a failing test."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(interval)
    return cond()
