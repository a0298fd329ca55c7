"""``tod mission ...``: generate and inspect missions (the only module here doing I/O)."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from tod_operator_sim.mission import Mission, from_geojson, generate_mission, to_geojson

MAX_MISSION_FILE_BYTES = 16 * 1024 * 1024


def shipped_mission_paths() -> list[Path]:
    """The example missions shipped inside the package."""
    return sorted((Path(__file__).parent / "missions").glob("*.geojson"))


def load_mission(path: Path) -> Mission:
    """Read and validate a mission GeoJSON file (``ValueError`` if malformed)."""
    if path.stat().st_size > MAX_MISSION_FILE_BYTES:
        raise ValueError(f"{path}: file larger than {MAX_MISSION_FILE_BYTES} bytes")
    return from_geojson(json.loads(path.read_text(encoding="utf-8")))


def dump_geojson(doc: dict[str, Any]) -> str:
    """JSON text with one feature per line (compact, yet diff-friendly)."""
    head = {k: v for k, v in doc.items() if k != "features"}
    feats = ",\n".join(json.dumps(f, separators=(",", ":")) for f in doc["features"])
    return json.dumps(head, separators=(",", ":"))[:-1] + ',"features":[\n' + feats + "\n]}\n"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="tod mission", description="Generate and inspect missions.")
    sub = p.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("generate", help="generate a mission on the synthetic city grid")
    g.add_argument("--seed", type=int, required=True, help="non-negative integer seed")
    g.add_argument("--out", type=Path, help="write GeoJSON here (default: stdout)")
    g.add_argument("--vehicle", default="veh-1", help="vehicle id [A-Za-z0-9_-]{1,64}")
    s = sub.add_parser("show", help="validate a mission file and print its intersection table")
    s.add_argument("file", type=Path)
    return p


def format_mission(m: Mission) -> str:
    """A human-readable summary of a mission."""
    lines = [
        f"mission {m.mission_id}  vehicle {m.vehicle_id}",
        f"grid {m.grid.nx}x{m.grid.ny} nodes, {m.grid.block_m:g} m blocks; "
        f"origin lon {m.origin.lon:.6f} lat {m.origin.lat:.6f}",
        f"route: {len(m.route_nodes)} nodes, {(len(m.route_nodes) - 1) * m.grid.block_m:.0f} m, "
        f"start {list(m.route_nodes[0])} end {list(m.route_nodes[-1])}",
        "",
        f"{'id':<6}{'node':<10}{'x_m':>8}{'y_m':>8}  {'man':<4}{'eta_s':>8}{'window_s':>10}",
    ]
    for it in m.intersections:
        lines.append(
            f"{it.id:<6}{list(it.node)!s:<10}{it.x:>8.0f}{it.y:>8.0f}  "
            f"{it.maneuver.value:<4}{it.eta_s:>8.1f}{it.window_s:>10.1f}"
        )
    counts = {k: 0 for k in ("st", "lt", "rt", "ut")}
    for it in m.intersections:
        counts[it.maneuver.value] += 1
    lines.append("")
    lines.append("maneuvers: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
    return "\n".join(lines)


def mission_main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.cmd == "generate":
            m = generate_mission(args.seed, vehicle_id=args.vehicle)
            text = dump_geojson(to_geojson(m))
            if args.out is None:
                sys.stdout.write(text)
            else:
                args.out.write_text(text, encoding="utf-8")
                print(
                    f"wrote {args.out} ({m.mission_id}, {len(m.intersections)} intersections)",
                    file=sys.stderr,
                )
            return 0
        print(format_mission(load_mission(args.file)))
        return 0
    except (ValueError, OSError) as e:  # json.JSONDecodeError is a ValueError
        print(f"tod mission: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(mission_main())
