"""``python -m tod_lab.fleet_sink``: the bare ceiling of ``tod bench fleet``.

Subscribe + decode + discard on the same router as the detector: the Zenoh callbacks copy the
sample into a bounded :class:`~tod_common.zenoh_io.Inbox` (as the detector's do), one worker
thread decodes each message with the project's codec (``codec.decode``, the detector's own first
step) and keeps the exact ingest lag of every message (``time.time_ns()`` after decoding minus the
header's ``t_wall_ns``). No verification, no state, no metrics: what the transport and the decoder
allow one Python process.

It prints ``ready`` once subscribed and stops at end of stdin (the bench closes it), then drains
for at most ``--drain`` seconds and writes its figures to ``--stats`` (JSON).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from array import array
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from tod_common.zenoh_io import Inbox, make_config
from tod_proto import codec, keys, tod_pb2

STREAMS: dict[str, type[Any]] = {keys.TELEMETRY: tod_pb2.Telemetry, keys.CMD_OPERATOR: tod_pb2.ControlCommand}


def _cpu_s() -> float:
    t = os.times()
    return t.user + t.system


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tod_lab.fleet_sink", description=__doc__)
    p.add_argument("--connect", required=True)
    p.add_argument("--queue-size", type=int, default=50_000)
    p.add_argument("--drain", type=float, default=5.0)
    p.add_argument("--stats", type=Path, required=True)
    ns = p.parse_args(argv)
    overflow = [0]

    def on_overflow(_stream: str) -> None:
        overflow[0] += 1

    inbox = Inbox(maxsize=ns.queue_size, on_overflow=on_overflow)
    lags = array("q")
    counts = {"decoded": 0, "bad": 0}
    stop = threading.Event()

    def work() -> None:
        while not stop.is_set():
            item = inbox.get(timeout=0.1)
            if item is None:
                continue
            vid = keys.parse_vehicle_key(item.key, item.stream)
            try:
                msg = codec.decode(STREAMS[item.stream], item.payload, key_vehicle=vid)
            except codec.BadMessage:
                counts["bad"] += 1
                continue
            lags.append(time.time_ns() - msg.header.t_wall_ns)
            counts["decoded"] += 1

    with zenoh.open(make_config("client", connect=[ns.connect])) as session:
        subs: list[Any] = [session.declare_subscriber(keys.wildcard(s), inbox.callback(s)) for s in STREAMS]
        worker = threading.Thread(target=work, name="sink", daemon=True)
        worker.start()
        cpu0 = _cpu_s()
        print("ready", flush=True)
        sys.stdin.read()  # until the bench closes our stdin
        deadline = time.monotonic() + ns.drain
        while inbox.qsize() and time.monotonic() < deadline:
            time.sleep(0.02)
        stop.set()
        worker.join(timeout=5)
        cpu = _cpu_s() - cpu0
        for s in subs:
            s.undeclare()
    lag = np.frombuffer(lags, dtype=np.int64) / 1e9 if len(lags) else np.zeros(0)
    out = {
        "decoded": counts["decoded"], "bad": counts["bad"], "overflow": overflow[0], "queued_at_end": inbox.qsize(),
        "lag_s": {"p50": float(np.percentile(lag, 50)) if lag.size else None,
                  "p99": float(np.percentile(lag, 99)) if lag.size else None,
                  "max": float(lag.max()) if lag.size else None},
        "cpu_s": cpu,
    }
    ns.stats.write_text(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
