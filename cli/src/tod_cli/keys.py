"""``tod keys``: generate, rotate and inspect the key file of the message authentication; benchmark its cost.

    tod keys generate --out keys.json          # a new key file (mode 0600), one current key per role
    tod keys rotate keys.json                  # new current keys, the old ones kept for verification
    tod keys public keys.json --out pub.json   # without the Ed25519 private keys (for receivers)
    tod keys show keys.json                    # ids, roles, algorithms: never a secret
    tod keys bench                             # sign/verify cost and the detector's share (target <= 20 %)
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from tod_common import keyring as kr
from tod_common import secoc, secoc_bench


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="tod keys", description="Keys of the SecOC-style message authentication.")
    sub = p.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("generate", help="write a new key file (mode 0600)")
    g.add_argument("--out", type=Path, required=True)
    g.add_argument("--force", action="store_true", help="overwrite an existing file")
    r = sub.add_parser("rotate", help="add a new current key per role, keeping the old ones for verification")
    r.add_argument("file", type=Path)
    r.add_argument("--role", action="append", choices=kr.ROLES, help="only these roles (repeatable; default all)")
    pub = sub.add_parser("public", help="the key file without the Ed25519 private keys (verify, never sign)")
    pub.add_argument("file", type=Path)
    pub.add_argument("--out", type=Path, required=True)
    pub.add_argument("--force", action="store_true")
    s = sub.add_parser("show", help="key ids, roles and algorithms (no secrets)")
    s.add_argument("file", type=Path, nargs="?", help="default: $TOD_KEYS_FILE / $TOD_KEYS")
    s.add_argument("--json", action="store_true")
    b = sub.add_parser("bench", help="sign/verify cost per message and its share of the detector's processing")
    b.add_argument("-n", type=int, default=3000, help="messages per figure (default 3000)")
    b.add_argument("--ticks", type=int, default=1200, help="simulated 100 ms ticks for the detector figure")
    return p


def _read_doc(path: Path) -> dict[str, Any]:
    kr.read_key_file(path)  # validates, with a clear error
    doc: dict[str, Any] = json.loads(path.read_text(encoding="utf-8"))
    return doc


def keys_main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.cmd == "generate":
            kr.write_key_file(args.out, kr.generate(), overwrite=args.force)
            print(f"wrote {args.out} (mode 0600): " + ", ".join(kr.read_key_file(args.out).ids()))
        elif args.cmd == "rotate":
            doc = kr.rotate(_read_doc(args.file), roles=tuple(args.role) if args.role else kr.ROLES)
            kr.write_key_file(args.file, doc, overwrite=True)
            print(f"rotated {args.file}: current " + ", ".join(sorted(kr.parse_keyring(doc).current.values())))
        elif args.cmd == "public":
            doc = kr.public_only(_read_doc(args.file))
            kr.write_key_file(args.out, doc, overwrite=args.force)
            print(f"wrote {args.out}: " + ", ".join(kr.parse_keyring(doc).ids()))
        elif args.cmd == "show":
            ring = kr.read_key_file(args.file) if args.file is not None else kr.load_keyring()
            if ring is None:
                print("tod keys show: no key file given and neither TOD_KEYS_FILE nor TOD_KEYS set", file=sys.stderr)
                return 2
            rows = kr.describe(ring)
            if args.json:
                print(json.dumps(rows, indent=2))
            else:
                print(f"{'id':<40}{'role':<16}{'alg':<18}{'current':<9}can_sign")
                for r in rows:
                    print(f"{r['id']:<40}{r['role']:<16}{r['alg']:<18}{'yes' if r['current'] else '':<9}"
                          f"{'yes' if r['can_sign'] else ''}")
        else:
            return bench_main(args.n, args.ticks)
    except FileExistsError as exc:
        print(f"tod keys: {exc.filename} exists (use --force to overwrite)", file=sys.stderr)
        return 2
    except (kr.KeyFileError, OSError) as exc:
        print(f"tod keys: {exc}", file=sys.stderr)
        return 2
    return 0


# -- the benchmark -----------------------------------------------------------------------------------

def _traffic(ring: kr.Keyring | None, ticks: int) -> tuple[bytes, list[tuple[str, bytes]]]:
    """A clean closed-loop run of one van (the real vehicle step loop and operator driver), as the detector
    receives it: the mission, then per tick the telemetry and the operator's command (signed when ``ring``)."""
    import numpy as np

    from tod_operator_sim.driver import Driver, DriverStyle, Observation
    from tod_operator_sim.mission import generate_mission, to_geojson
    from tod_proto import codec, keys, tod_pb2
    from tod_vehicle_sim.loop import StepLoop
    from tod_vehicle_sim.plant import draw_vehicle
    from tod_vehicle_sim.service import start_pose

    vid = "van-1"
    m = generate_mission(1, vid)
    geo = json.dumps(to_geojson(m))
    mission = tod_pb2.Mission(header=codec.header(vid, 0, 0.0), mission_id=m.mission_id, geojson=geo)
    loop = StepLoop(command_timeout_s=0.5, noise_rng=np.random.default_rng(0))
    origin, x, y, heading = start_pose(geo)
    loop.join(vid, "ev2", origin, x, y, heading, draw_vehicle("ev2", "nominal", 0))
    rng = np.random.default_rng(0)
    driver = Driver(m, style=DriverStyle.for_profile("fixed", rng), rng=rng)
    veh = secoc.Signer(ring, "vehicle") if ring is not None else None
    op = secoc.Signer(ring, "operator") if ring is not None else None
    mission_bytes = op.payload(mission, keys.MISSION) if op is not None else mission.SerializeToString()
    out: list[tuple[str, bytes]] = []
    for k in range(ticks):
        (tel,) = loop.tick()
        px, py = origin.to_xy(tel.longitude_deg, tel.latitude_deg)
        c = driver.observe(Observation(tel.header.t_sim, px, py, tel.heading_rad, tel.velocity_mps))
        cmd = tod_pb2.ControlCommand(header=codec.header(vid, k, tel.header.t_sim), steering_wheel_deg=c.sw_deg,
                                     accelerator_pct=c.accel_pct, brake_pct=c.brake_pct)
        loop.command(0, cmd)
        out.append((keys.TELEMETRY, veh.payload(tel, keys.TELEMETRY_RAW) if veh is not None
                    else tel.SerializeToString()))
        out.append((keys.CMD_OPERATOR, op.payload(cmd, keys.CMD_OPERATOR) if op is not None
                    else cmd.SerializeToString()))
    return mission_bytes, out


def detector_processing_us(ring: kr.Keyring | None, ticks: int) -> tuple[float, float, float]:
    """(median, mean) wall time of the detector service's ``handle`` per message (decode, verify when
    ``ring``, core) on a clean run, with its real core (turn models, residual) and store, and the mean time
    its authentication gate spent per message (0 without ``ring``)."""
    import tempfile

    import zenoh
    from prometheus_client import CollectorRegistry

    from tod_common.zenoh_io import Received, make_config
    from tod_detector.core import CoreConfig, DetectorCore
    from tod_detector.missions import parse_mission
    from tod_detector.physics_stage import shipped_stage
    from tod_detector.residual import ResidualCalibration
    from tod_detector.service import DetectorService
    from tod_detector.store_sqlite import SqliteAlertRepository
    from tod_proto import keys

    mission, traffic = _traffic(ring, ticks)
    auth = secoc.AuthConfig(ring, ring is not None)
    times: list[float] = []
    with tempfile.TemporaryDirectory() as tmp, zenoh.open(make_config("peer")) as session:
        repo = SqliteAlertRepository(Path(tmp) / "bench.sqlite")
        core = DetectorCore(CoreConfig(max_vehicles=16, idle_ttl_s=300.0, stale_after_s=30.0),
                            turn_stage=shipped_stage(lambda _fs: None), residual=ResidualCalibration.load())
        service = DetectorService(session, core, repo, CollectorRegistry(), auth=auth)
        parsed = parse_mission(Received(keys.MISSION, keys.vehicle_key("van-1", keys.MISSION), mission, 0))
        service._on_parsed(parsed)
        service.install_missions()
        for k, (stream, payload) in enumerate(traffic):
            item = Received(stream, keys.vehicle_key("van-1", stream), payload, time.time_ns())
            t0 = time.perf_counter()
            service.handle(item)
            times.append(time.perf_counter() - t0)
            if k % 20 == 19:
                service.flush()
        repo.close()
        gate = service.auth.seconds
        verify_mean = gate._sum.get() / len(times) if ring is not None else 0.0
    return statistics.median(times) * 1e6, statistics.fmean(times) * 1e6, verify_mean * 1e6


def bench_main(n: int, ticks: int) -> int:
    figures = secoc_bench.bench(max(10, n))
    for k, v in figures.items():
        print(f"{k:36s} {v:9.1f} us")
    ring = kr.parse_keyring(kr.generate())
    base, base_mean, _ = detector_processing_us(None, ticks)
    with_auth, auth_mean, verify_mean = detector_processing_us(ring, ticks)
    print(f"{'detector_processing_no_auth_us':36s} {base:9.1f} us   median per message (mean {base_mean:.1f}), "
          "telemetry + commands of a clean run")
    print(f"{'detector_processing_auth_us':36s} {with_auth:9.1f} us   median (mean {auth_mean:.1f})")
    print(f"{'detector_verify_us':36s} {verify_mean:9.1f} us   mean per message spent verifying (same run)")
    print(f"{'verification_share':36s} {100 * verify_mean / auth_mean:9.1f} %    of the detector's per-message "
          "processing time (target <= 20 %)")
    print(f"{'processing_difference':36s} {100 * (with_auth - base) / with_auth:9.1f} %    median with vs without "
          "auth (includes the core's work on authenticated health reports)")
    return 0


if __name__ == "__main__":
    sys.exit(keys_main())
