"""Regenerate (or check) the Python bindings from the .proto files.

    python proto/generate.py          # write src/tod_proto/*_pb2.py(i)
    python proto/generate.py --check  # exit 1 when the committed bindings are stale

The bindings are committed so that installing the package needs no protoc; the
check runs in the test suite, so a .proto edit without regeneration fails CI.
"""

from __future__ import annotations

import argparse
import filecmp
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
PROTO_DIR = HERE / "tod" / "v1"
OUT_DIR = HERE / "src" / "tod_proto"
OUTPUTS = ("tod_pb2.py", "tod_pb2.pyi")


def generate(out_dir: Path) -> None:
    from grpc_tools import protoc  # build-time tool only

    args = [
        "protoc",
        f"-I{PROTO_DIR}",
        f"--python_out={out_dir}",
        f"--pyi_out={out_dir}",
        *sorted(str(p) for p in PROTO_DIR.glob("*.proto")),
    ]
    if protoc.main(args) != 0:
        raise SystemExit("protoc failed")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--check", action="store_true", help="only compare, write nothing")
    ns = parser.parse_args(argv)
    if not ns.check:
        generate(OUT_DIR)
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        generate(Path(tmp))
        stale = [n for n in OUTPUTS if not filecmp.cmp(Path(tmp) / n, OUT_DIR / n, shallow=False)]
    if stale:
        print(f"stale generated bindings: {', '.join(stale)}; run python proto/generate.py")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
