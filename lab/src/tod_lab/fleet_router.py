"""``python -m tod_lab.fleet_router tcp/127.0.0.1:<port>``: a Zenoh router in its own process.

The load test's hub when ``zenohd`` is not installed (the tests' router, tests/robustness/conftest.py):
a Python process holding a Zenoh session in router mode (the Rust router runs inside it; Python only
waits). Prints ``ready`` once listening.
"""

from __future__ import annotations

import sys
import threading

import zenoh

from tod_common.zenoh_io import make_config


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: python -m tod_lab.fleet_router <endpoint>", file=sys.stderr)
        return 2
    with zenoh.open(make_config("router", listen=[args[0]])):
        print("ready", flush=True)
        threading.Event().wait()
    return 0


if __name__ == "__main__":
    sys.exit(main())
