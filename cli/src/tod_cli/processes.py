"""Child processes of the local stack: started as separate OS processes, never orphaned.

Each child gets ``PR_SET_PDEATHSIG`` (Linux) so it receives SIGTERM if the launcher
dies without cleaning up; :meth:`ProcessGroup.stop` sends SIGTERM, waits, then
SIGKILLs whatever is left.
"""

from __future__ import annotations

import ctypes
import logging
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO

log = logging.getLogger("tod.launcher")

_PR_SET_PDEATHSIG = 1


def die_with_parent() -> None:  # runs in the child between fork and exec
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    except OSError:
        pass


@dataclass
class Child:
    name: str
    proc: subprocess.Popen[bytes]
    log_path: Path
    log_file: IO[bytes]


class ProcessGroup:
    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        self.children: list[Child] = []
        log_dir.mkdir(parents=True, exist_ok=True)

    def start(self, name: str, module: str, args: list[str], env: dict[str, str] | None = None) -> Child:
        path = self.log_dir / f"{name}.log"
        fh = path.open("wb")
        full_env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        proc = subprocess.Popen(
            [sys.executable, "-m", module, *args],
            stdout=fh,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=full_env,
            preexec_fn=die_with_parent if sys.platform == "linux" else None,
        )
        child = Child(name, proc, path, fh)
        self.children.append(child)
        log.info("started %s (pid %d), log %s", name, proc.pid, path)
        return child

    def dead(self) -> list[Child]:
        return [c for c in self.children if c.proc.poll() is not None]

    def stop(self, timeout_s: float = 8.0) -> None:
        for c in self.children:
            if c.proc.poll() is None:
                c.proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout_s
        for c in self.children:
            remaining = max(0.1, deadline - time.monotonic())
            try:
                c.proc.wait(timeout=remaining)
            except subprocess.TimeoutExpired:
                log.warning("%s did not stop in time; killing it", c.name)
                c.proc.kill()
                c.proc.wait(timeout=5)
            c.log_file.close()

    def pids(self) -> list[int]:
        return [c.proc.pid for c in self.children]
