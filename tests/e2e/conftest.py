"""The one demo run shared by the e2e tests of the world and of the detector."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import zenoh

from tod_common.seq import SeqTracker
from tod_common.zenoh_io import free_port, make_config
from tod_proto import codec, keys, tod_pb2

TIME_SCALE = 10.0
STREAMS = {keys.TELEMETRY: tod_pb2.Telemetry, keys.TELEMETRY_RAW: tod_pb2.Telemetry,
           keys.CMD_OPERATOR: tod_pb2.ControlCommand, keys.CMD_VEHICLE: tod_pb2.ControlCommand}


def _demo_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "tod_cli.main", "demo", "--no-live", *args]


@pytest.fixture
def demo_cmd() -> Callable[..., list[str]]:
    """The command line of ``tod demo --no-live`` with extra flags."""
    return _demo_cmd


class StreamWatcher:
    """A test subscriber: per (vehicle, stream) sequence tracking and sim-time span."""

    def __init__(self, endpoint: str) -> None:
        self.endpoint = endpoint
        self.seqs: dict[tuple[str, str], SeqTracker] = defaultdict(SeqTracker)
        self.span: dict[tuple[str, str], list[float]] = {}
        self.lock = threading.Lock()
        self.session: Any = None
        self.subs: list[Any] = []

    def start(self) -> None:
        self.session = zenoh.open(make_config("client", connect=[self.endpoint]))
        for stream in STREAMS:
            self.subs.append(self.session.declare_subscriber(keys.wildcard(stream), self._cb(stream)))

    def _cb(self, stream: str) -> Any:
        def on_sample(sample: Any) -> None:  # test code: decoding here is cheap and keeps it simple
            vid = keys.parse_vehicle_key(str(sample.key_expr), stream)
            msg = codec.decode(STREAMS[stream], sample.payload.to_bytes(), key_vehicle=vid)
            with self.lock:
                self.seqs[(vid or "?", stream)].observe(msg.header.seq)
                span = self.span.setdefault((vid or "?", stream), [msg.header.t_sim, msg.header.t_sim])
                span[1] = msg.header.t_sim

        return on_sample

    def stop(self) -> None:
        if self.session is not None:
            self.session.close()


@dataclass
class DemoRun:
    summary: dict[str, Any]
    watcher: StreamWatcher
    log_dir: Path


@pytest.fixture(scope="session")
def demo_run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[DemoRun]:
    out = tmp_path_factory.mktemp("demo")
    port = free_port()
    summary_path = out / "summary.json"
    watcher = StreamWatcher(f"tcp/127.0.0.1:{port}")
    proc = subprocess.Popen(
        _demo_cmd("--time-scale", str(TIME_SCALE), "--summary", str(summary_path), "--log-dir", str(out / "logs"),
                 "--port", str(port)),
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
    )
    # connect the watcher once the launcher's router is up
    deadline = time.monotonic() + 30
    while not (out / "logs" / "pids.json").exists() and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.1)
    watcher.start()
    try:
        output, _ = proc.communicate(timeout=400)
    finally:
        if proc.poll() is None:
            proc.kill()
        watcher.stop()
    text = output.decode(errors="replace")
    assert proc.returncode == 0, text[-4000:] + "".join(
        f"\n--- {p.name}\n" + p.read_text()[-3000:] for p in (out / "logs").glob("*.log"))
    yield DemoRun(json.loads(summary_path.read_text()), watcher, out / "logs")
