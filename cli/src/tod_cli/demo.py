"""``tod demo``: the whole stack as separate OS processes on 127.0.0.1, playing the scenario.

The launcher hosts an embedded Zenoh router (listening on a free loopback port,
multicast scouting off); every service is a client of it. It generates the two
missions, starts the MITM proxy, the vehicle and operator simulators (and the
detector when it is installed), plays the scenario of :mod:`tod_cli.scenario`,
shows a live table, and writes a JSON summary at the end.

Message authentication is on by default: the launcher writes a key file into the log
directory (``keys.json``, mode 0600) and hands it to every service (``TOD_KEYS_FILE``);
the MITM runs as an ``insider`` holding the symmetric keys, so that its attacks are
re-signed and the detector's physics and context stages stay under test (``--outsider``:
a MITM without keys, whose every rewrite is rejected as ``auth``; ``--no-auth``: no keys).
The launcher's road closures are signed as the ``infrastructure`` role.

The REST writes of the MITM and the detector need a bearer token: the launcher makes one
per service and run (``mitm-token`` and ``detector-token`` in the log directory, mode
0600; ``tod attack --token-file <log dir>/mitm-token`` arms attacks on the running demo).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import logging
import math
import os
import secrets
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import zenoh
from rich.console import Console
from rich.live import Live
from rich.table import Table

from tod_cli.metrics import histogram_summary
from tod_cli.observer import Observer, VehicleView
from tod_cli.processes import ProcessGroup
from tod_cli.scenario import VEHICLES, Director, node_id, plan_for
from tod_common import keyring
from tod_common.maneuver import approach_passage
from tod_common.secoc import Signer
from tod_common.zenoh_io import declare_publisher, free_port, make_config
from tod_operator_sim.grid import Node
from tod_operator_sim.mission import Intersection, Mission, generate_mission, to_geojson
from tod_proto import codec, keys, tod_pb2
from tod_vehicle_sim.plant import PLANTS

log = logging.getLogger("tod.demo")

ZONE_RADIUS_M = 25.0
END_RADIUS_M = 15.0


@dataclass
class DemoOptions:
    duration_s: float | None = None
    time_scale: float = 5.0
    summary: Path | None = None
    log_dir: Path = Path("out/demo")
    live: bool = True
    max_wall_s: float = 900.0
    port: int = 0  # router port; 0 = a free one
    plant: str = "spread"  # vehicle-sim plant profile (tod_vehicle_sim.plant)
    auth: bool = True  # message authentication (a key file in log_dir for every service)
    insider: bool = True  # with auth: the MITM holds the symmetric keys and re-signs what it modifies
    fleet: int = 0  # vans in all (0: the scenario's two); the others are fleet-0001.. driven by the same processes

    @property
    def fleet_vans(self) -> int:
        """Vans beyond the scenario's (operator-sim and vehicle-sim ``--fleet``)."""
        return max(0, self.fleet - len(VEHICLES))


def parse_args(argv: list[str]) -> DemoOptions:
    p = argparse.ArgumentParser(prog="tod demo", description=__doc__)
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop cleanly after S wall seconds (default: when every mission is completed)")
    p.add_argument("--time-scale", type=float, default=None, metavar="K",
                   help="run K times faster than real time (default 5; 1 with --fleet)")
    p.add_argument("--summary", type=Path, default=None, metavar="FILE", help="write the JSON summary here")
    p.add_argument("--log-dir", type=Path, default=Path("out/demo"), help="child process logs and missions")
    p.add_argument("--no-live", action="store_true", help="no live console table (periodic lines instead)")
    p.add_argument("--port", type=int, default=0,
                   help="loopback port of the embedded Zenoh router (default: a free port)")
    p.add_argument("--plant", choices=PLANTS, default="spread",
                   help="vehicle plant profile: spread (default: each van drawn from a fleet distribution, each "
                        "operator's driving from the driver profiles), nominal (the bare physics core, one fixed "
                        "driver style), adverse (spread plus low friction, gusts, grades, 3x sensor noise)")
    p.add_argument("--no-auth", action="store_true",
                   help="no message authentication (default: a key file in the log directory for every service)")
    p.add_argument("--outsider", action="store_true",
                   help="the MITM holds no keys: whatever it rewrites fails verification (default: insider)")
    p.add_argument("--fleet", type=int, default=0, metavar="N",
                   help=f"N vans in all: the scenario's {len(VEHICLES)} plus fleet-0001.. on generated missions, "
                        "driven by the same operator-sim and vehicle-sim processes (the live table follows the "
                        "scenario's vans and counts the fleet's alerts)")
    ns = p.parse_args(argv)
    if ns.time_scale is None:
        ns.time_scale = 1.0 if ns.fleet else 5.0
    if ns.fleet and not len(VEHICLES) <= ns.fleet <= 5000:
        p.error(f"--fleet must be in [{len(VEHICLES)}, 5000]")
    if ns.no_auth and ns.outsider:
        p.error("--outsider needs authentication (drop --no-auth)")
    if not (0 < ns.time_scale <= 100):
        p.error("--time-scale must be in (0, 100]")
    if ns.duration is not None and ns.duration <= 0:
        p.error("--duration must be positive")
    return DemoOptions(ns.duration, ns.time_scale, ns.summary, ns.log_dir, not ns.no_live, port=ns.port,
                       plant=ns.plant, auth=not ns.no_auth, insider=not ns.outsider, fleet=ns.fleet)


def mission_completed(view: VehicleView) -> bool:
    if view.mission is None or view.last is None or not view.poses:
        return False
    ex, ey = view.mission.route[-1]
    p = view.poses[-1]
    return math.hypot(p.x - ex, p.y - ey) < END_RADIUS_M and abs(view.last.velocity_mps) < 0.3


def executed_maneuvers(view: VehicleView) -> list[dict[str, Any]]:
    m = view.mission
    if m is None:
        return []
    out = []
    for it in m.intersections:
        px, py = m.grid.xy(m.route_nodes[it.route_index - 1])
        passage = approach_passage(view.poses, it.x, it.y, ZONE_RADIUS_M, math.atan2(it.y - py, it.x - px))
        out.append({
            "id": it.id,
            "expected": str(it.maneuver),
            "executed": None if passage is None else str(passage.maneuver),
            "t_sim": None if passage is None else round(passage.t_enter, 2),
        })
    return out


def _installed(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except ModuleNotFoundError:  # the parent package is not installed
        return False


class Stack:
    """The running processes plus the launcher's own Zenoh session."""

    def __init__(self, opts: DemoOptions, missions: dict[str, Mission], configs: dict[str, str]) -> None:
        self.opts = opts
        self.missions = missions
        self.configs = configs
        self.port = opts.port or free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.mitm_api_port = free_port()
        self.detector_api_port = free_port()
        self.metrics_ports = {"vehicle-sim": free_port(), "operator-sim": free_port()}
        self.procs = ProcessGroup(opts.log_dir)
        self.session: Any = None
        self.observer: Observer | None = None
        self.http = httpx.Client(timeout=5.0)
        self.context_pubs: dict[str, Any] = {}
        self.context_seq = 0
        self.has_detector = _installed("tod_detector.__main__")
        self.keys_path = opts.log_dir / "keys.json"
        self.tokens = {"mitm": secrets.token_urlsafe(32), "detector": secrets.token_urlsafe(32)}
        self.context_signer: Signer | None = None

    @property
    def mitm_url(self) -> str:
        return f"http://127.0.0.1:{self.mitm_api_port}"

    @property
    def console_url(self) -> str:
        """The operator console the detector serves at ``/`` (its REST API under /api/v1, docs at /docs)."""
        return f"http://127.0.0.1:{self.detector_api_port}/"

    def access_lines(self) -> list[str]:
        """What an operator needs to reach the running demo: the console URL and the REST write tokens."""
        lines = []
        if self.has_detector:
            lines += [f"console: {self.console_url}  (REST API {self.console_url}api/v1, docs {self.console_url}docs)",
                      f"detector REST writes (ack, resolve, comments, silences): Authorization: Bearer "
                      f"{self.tokens['detector']}  (token file {self.opts.log_dir / 'detector-token'})"]
        lines.append(f"MITM API: {self.mitm_url}  (tod attack --url {self.mitm_url} --token-file "
                     f"{self.opts.log_dir / 'mitm-token'})")
        return lines

    def write_keys(self) -> dict[str, str]:
        """A fresh key file in the log directory (mode 0600); the environment that hands it to a service."""
        if not self.opts.auth:
            return {"TOD_KEYS_FILE": "", "TOD_KEYS": ""}
        self.opts.log_dir.mkdir(parents=True, exist_ok=True)
        keyring.write_key_file(self.keys_path, keyring.generate(), overwrite=True)
        self.context_signer = Signer(keyring.read_key_file(self.keys_path), "infrastructure")
        return {"TOD_KEYS_FILE": str(self.keys_path), "TOD_KEYS": ""}

    def write_tokens(self) -> dict[str, str]:
        """The REST bearer tokens of this run (files in the log directory, mode 0600); the environment that
        hands them to the services."""
        self.opts.log_dir.mkdir(parents=True, exist_ok=True)
        for name, token in self.tokens.items():
            keyring.write_secret_file(self.opts.log_dir / f"{name}-token", token + "\n")
        # the file variables cleared: one inherited from the shell would contradict the token given here
        return {"TOD_MITM_TOKEN": self.tokens["mitm"], "TOD_DETECTOR_TOKEN": self.tokens["detector"],
                "TOD_MITM_TOKEN_FILE": "", "TOD_DETECTOR_TOKEN_FILE": ""}

    def start(self) -> None:
        env = {**self.write_keys(), **self.write_tokens()}
        self.session = zenoh.open(make_config("router", listen=[self.endpoint]))
        self.observer = Observer(self.session, self.missions)
        self.observer.start()
        common = ["--connect", self.endpoint, "--time-scale", str(self.opts.time_scale)]
        insider = ["--insider"] if self.opts.auth and self.opts.insider else []
        vans = len(self.missions) + self.opts.fleet_vans
        room = ["--max-vehicles", str(vans + 100)] if vans + 100 > 1000 else []  # the services' defaults: ~1,000
        fleet = ["--fleet", str(self.opts.fleet_vans)] if self.opts.fleet_vans else []
        self.procs.start("mitm-proxy", "tod_mitm_proxy",
                         [*common, "--api-port", str(self.mitm_api_port), *insider, *room], env=env)
        if self.has_detector:
            self.procs.start("detector", "tod_detector", [*common, "--api-port", str(self.detector_api_port),
                                                           "--db", str(self.opts.log_dir / "alerts.sqlite"), *room],
                             env=env)
        mission_args: list[str] = []
        for vid, m in self.missions.items():
            path = self.opts.log_dir / f"mission-{vid}.geojson"
            path.write_text(json.dumps(to_geojson(m)))
            mission_args += ["--mission", f"{vid}={path}"]
        driver_seeds = {v[0]: v[3] for v in VEHICLES}
        for vid in self.missions:
            mission_args += ["--driver-seed", f"{vid}={driver_seeds.get(vid, 0)}"]
        driver = "fixed" if self.opts.plant == "nominal" else "drawn"  # as tod eval's datasets drive
        self.procs.start("operator-sim", "tod_operator_sim",
                         [*common, *mission_args, "--driver-profile", driver, *fleet,
                          "--metrics-port", str(self.metrics_ports["operator-sim"])], env=env)
        vehicle_args = [a for vid, c in self.configs.items() for a in ("--vehicle", f"{vid}:{c}")]
        self.procs.start("vehicle-sim", "tod_vehicle_sim",
                         [*common, *vehicle_args, "--plant", self.opts.plant, *fleet,
                          "--metrics-port", str(self.metrics_ports["vehicle-sim"])], env=env)
        (self.opts.log_dir / "pids.json").write_text(json.dumps(
            {"launcher": os.getpid(), "children": {c.name: c.proc.pid for c in self.procs.children},
             "zenoh": self.endpoint, "mitm_api": self.mitm_url,
             "detector_api": f"http://127.0.0.1:{self.detector_api_port}" if self.has_detector else None,
             "console": self.console_url if self.has_detector else None,
             "metrics": {"mitm-proxy": f"{self.mitm_url}/metrics",
                         **{name: f"http://127.0.0.1:{port}/metrics" for name, port in self.metrics_ports.items()},
                         **({"detector": f"http://127.0.0.1:{self.detector_api_port}/metrics"}
                            if self.has_detector else {})}}, indent=2))
        self.wait_ready()

    def wait_ready(self, timeout_s: float = 60.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.procs.dead():
                raise RuntimeError(f"{self.procs.dead()[0].name} exited during start-up; see {self.opts.log_dir}")
            try:
                if self.http.get(f"{self.mitm_url}/readyz").status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise RuntimeError("the MITM proxy did not become healthy in time")

    # -- scenario side effects ----------------------------------------------------------------------
    def publish_closure(self, vehicle_id: str, it: Intersection, a: Node, b: Node, t_sim: float) -> None:
        m = self.missions[vehicle_id]
        lon, lat = m.origin.to_lonlat(it.x, it.y)
        pub = self.context_pubs.get(vehicle_id)
        if pub is None:
            pub = self.context_pubs[vehicle_id] = declare_publisher(
                self.session, keys.vehicle_key(vehicle_id, keys.CONTEXT))
        ev = tod_pb2.ContextEvent(
            header=codec.header(vehicle_id, self.context_seq, t_sim),
            event_id=f"closure-{it.id}", kind=tod_pb2.CONTEXT_KIND_ROAD_CLOSURE, intersection_id=it.id,
            latitude_deg=lat, longitude_deg=lon, radius_m=m.grid.block_m * 0.75, t_start=t_sim, active=True,
            closed_edges=[tod_pb2.GridEdge(from_node=node_id(a), to_node=node_id(b))],
            description=f"road closed after {it.id} (roadworks)",
        )
        self.context_seq += 1
        signer = self.context_signer
        pub.put(ev.SerializeToString() if signer is None else signer.payload(ev, keys.CONTEXT))

    def start_attack(self, spec: dict[str, Any]) -> str:
        r = self.http.post(f"{self.mitm_url}/api/v1/attacks", json=spec,
                           headers={"Authorization": f"Bearer {self.tokens['mitm']}"})
        r.raise_for_status()
        return str(r.json()["id"])

    def mitm_status(self) -> dict[str, Any]:
        try:
            r = self.http.get(f"{self.mitm_url}/api/v1/status")
            return dict(r.json()) if r.status_code == 200 else {}
        except httpx.HTTPError:
            return {}

    def alerts(self) -> list[dict[str, Any]]:
        if not self.has_detector:
            return []
        try:
            r = self.http.get(f"http://127.0.0.1:{self.detector_api_port}/api/v1/alerts", params={"limit": 1000})
            return list(r.json().get("items", [])) if r.status_code == 200 else []
        except httpx.HTTPError:
            return []

    def detector_metrics(self) -> dict[str, Any]:
        """Ingest lag and per-message processing cost, read off the detector's /metrics."""
        if not self.has_detector:
            return {}
        try:
            text = self.http.get(f"http://127.0.0.1:{self.detector_api_port}/metrics").text
        except httpx.HTTPError:
            return {}
        out: dict[str, Any] = {}
        vehicles = gauge_value(text, "tod_detector_vehicles")
        if vehicles is not None:
            out["vehicles_tracked"] = int(vehicles)
        for key, name in (("ingest_lag_s", "tod_detector_ingest_lag_seconds"),
                          ("processing_s", "tod_detector_processing_seconds"),
                          ("auth_verify_s", "tod_detector_auth_verify_seconds")):
            summary = histogram_summary(text, name)
            if summary is not None:
                out[key] = {k: (round(v, 7) if isinstance(v, float) else v) for k, v in summary.items()}
        return out

    def auth_failures(self) -> dict[str, dict[str, float]]:
        """Messages each receiver rejected as ``auth``, by ``stream/reason`` (read off their /metrics)."""
        urls = {"vehicle-sim": f"http://127.0.0.1:{self.metrics_ports['vehicle-sim']}/metrics",
                "operator-sim": f"http://127.0.0.1:{self.metrics_ports['operator-sim']}/metrics"}
        if self.has_detector:
            urls["detector"] = f"http://127.0.0.1:{self.detector_api_port}/metrics"
        out: dict[str, dict[str, float]] = {}
        for name, url in urls.items():
            try:
                text = self.http.get(url).text
            except httpx.HTTPError:
                continue
            out[name] = auth_failures_from_metrics(text, f"tod_{name.replace('-', '_')}_auth_failures_total")
        return out

    def stop(self) -> None:
        self.procs.stop()
        if self.observer is not None:
            self.observer.stop()
        if self.session is not None:
            self.session.close()
        self.http.close()


def gauge_value(text: str, name: str) -> float | None:
    """The value of an unlabelled gauge in a /metrics text (None when absent)."""
    from prometheus_client.parser import text_string_to_metric_families

    for fam in text_string_to_metric_families(text):
        for sample in fam.samples:
            if sample.name == name:
                return float(sample.value)
    return None


def auth_failures_from_metrics(text: str, name: str) -> dict[str, float]:
    """``{"<stream>/<reason>": count}`` of the non-zero series of ``name`` in a /metrics text."""
    from prometheus_client.parser import text_string_to_metric_families

    out: dict[str, float] = {}
    for fam in text_string_to_metric_families(text):
        for sample in fam.samples:
            if sample.name == name and sample.value > 0:
                out[f"{sample.labels.get('stream')}/{sample.labels.get('reason')}"] = sample.value
    return out


def live_table(stack: Stack, status: dict[str, Any], directors: dict[str, Director]) -> Table:
    t = Table(title=f"PCADS demo  (time scale x{stack.opts.time_scale:g})", expand=False)
    for col in ("vehicle", "config", "t_sim", "lat, lon", "speed km/h", "next intersection", "attack", "alerts"):
        t.add_column(col)
    attacks = status.get("attacks", [])
    recent: list[tuple[int, tod_pb2.Alert]] = []
    assert stack.observer is not None
    with stack.observer.lock:
        for vid, view in stack.observer.vehicles.items():
            tl = view.last
            if tl is None:
                t.add_row(vid, stack.configs[vid], "-", "waiting", "-", "-", "-", "-")
                continue
            nxt = "-"
            if view.mission is not None and view.poses:
                p = view.poses[-1]
                ahead = [it for it in view.mission.intersections
                         if math.hypot(p.x - it.x, p.y - it.y) < 200 and it.route_index > 0]
                if ahead:
                    it = min(ahead, key=lambda i: math.hypot(p.x - i.x, p.y - i.y))
                    nxt = f"{it.id} {it.maneuver} {math.hypot(p.x - it.x, p.y - it.y):.0f} m"
            mine = [a for a in attacks if a.get("vehicle_id") == vid and a.get("state") in ("armed", "active")]
            att = ", ".join(f"{a.get('profile')} {a.get('state')}" for a in mine) or "-"
            if mission_completed(view):
                nxt = "mission completed"
            firing, total = view.alert_counts()
            t.add_row(vid, stack.configs[vid], f"{tl.header.t_sim:7.1f}",
                      f"{tl.latitude_deg:.5f}, {tl.longitude_deg:.5f}", f"{tl.velocity_mps * 3.6:5.1f}",
                      nxt, att, f"{firing} firing / {total}")
            recent.extend((a.header.t_wall_ns, a)
                          for a in sorted(view.alerts.values(), key=lambda a: a.header.t_wall_ns)[-3:])
    if stack.opts.fleet_vans:
        n = stack.opts.fleet_vans
        firing, total = stack.observer.fleet_alert_counts()
        t.add_row(f"fleet-0001..{n:04d}", f"{n} vans", "-", "-", "-", "-", "-", f"{firing} firing / {total}")
    if recent:
        names = {tod_pb2.ALERT_STATUS_FIRING: "FIRING", tod_pb2.ALERT_STATUS_SUPPRESSED: "suppressed",
                 tod_pb2.ALERT_STATUS_RESOLVED: "resolved"}
        t.caption = "\n".join(f"{names.get(a.status, '?')} {a.kind}: {a.summary}"
                               for _, a in sorted(recent, key=lambda r: r[0])[-4:])
    return t


def build_summary(stack: Stack, wall_s: float, status: dict[str, Any], directors: dict[str, Director],
                  alerts: list[dict[str, Any]]) -> dict[str, Any]:
    assert stack.observer is not None
    vehicles: dict[str, Any] = {}
    for vid, view in stack.observer.vehicles.items():
        raw = view.last_raw or view.last
        vehicles[vid] = {
            "config": stack.configs[vid],
            "mission_id": view.mission.mission_id if view.mission else None,
            "mission_completed": mission_completed(view),
            "telemetry_published": (raw.header.seq + 1) if raw is not None else 0,
            "commands_received": view.last.commands_received if view.last is not None else 0,
            "intersections": executed_maneuvers(view),
            "streams": {s: st.as_dict() for s, st in view.streams.items()},
            "scenario_events": directors[vid].events if vid in directors else [],
        }
    attacks = [
        {k: a.get(k) for k in ("id", "vehicle_id", "profile", "t_start", "t_end", "stealth", "state", "modified")}
        for a in status.get("attacks", [])
    ]
    return {
        "duration_s": round(wall_s, 2),
        "time_scale": stack.opts.time_scale,
        "plant": stack.opts.plant,
        "vehicles": vehicles,
        "mitm": {"forwarded": status.get("forwarded", 0), "modified": status.get("modified", 0),
                 "attacks": attacks},
        "alerts": alerts,
        "console": stack.console_url if stack.has_detector else None,
        "fleet": {"vans": len(stack.missions) + stack.opts.fleet_vans, "fleet_vans": stack.opts.fleet_vans,
                  "alerts_firing": stack.observer.fleet_alert_counts()[0],
                  "alerts": stack.observer.fleet_alert_counts()[1]},
        "auth": {"enabled": stack.opts.auth, "mitm": ("insider" if stack.opts.insider else "outsider")
                 if stack.opts.auth else "no keys"},
    }


def write_trajectories(stack: Stack, log_dir: Path) -> None:
    """The delivered trajectory of each vehicle as CSV (t_sim, x, y, heading), for plots and post-mortems."""
    if stack.observer is None:
        return
    for vid, view in stack.observer.vehicles.items():
        lines = ["t_sim,x_m,y_m,heading_rad"] + [f"{p.t_sim:.2f},{p.x:.2f},{p.y:.2f},{p.heading:.4f}"
                                                  for p in view.poses]
        (log_dir / f"trajectory-{vid}.csv").write_text("\n".join(lines) + "\n")


def run_demo(opts: DemoOptions, console: Console | None = None) -> dict[str, Any]:
    console = console or Console(stderr=True)
    missions = {vid: generate_mission(seed, vid) for vid, _c, seed, _d in VEHICLES}
    configs = {vid: c for vid, c, _s, _d in VEHICLES}
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    stack = Stack(opts, missions, configs)
    t0 = time.monotonic()
    status: dict[str, Any] = {}
    alerts: list[dict[str, Any]] = []
    detector_figures: dict[str, Any] = {}
    auth_failures: dict[str, dict[str, float]] = {}
    directors: dict[str, Director] = {}
    try:
        stack.start()
        for line in stack.access_lines():
            console.print(line, highlight=False, soft_wrap=True)
        vid0 = VEHICLES[0][0]
        directors[vid0] = Director(
            vid0, missions[vid0], plan_for(missions[vid0]),
            publish_closure=lambda it, a, b, t: stack.publish_closure(vid0, it, a, b, t),
            start_attack=stack.start_attack,
        )
        live = Live(console=console, refresh_per_second=4, transient=False) if opts.live else None
        if live is not None:
            live.start()
        last_status = 0.0
        last_line = 0.0
        try:
            while not stop.is_set():
                time.sleep(0.05)
                now = time.monotonic()
                if now - last_status > 0.5:
                    status, last_status = stack.mitm_status(), now
                states = {str(a.get("id")): str(a.get("state")) for a in status.get("attacks", [])}
                assert stack.observer is not None
                with stack.observer.lock:
                    for vid, d in directors.items():
                        view = stack.observer.vehicles[vid]
                        if view.poses:
                            p = view.poses[-1]
                            d.tick(p.t_sim, p.x, p.y, p.heading, states)
                    done = all(mission_completed(v) for v in stack.observer.vehicles.values())
                if live is not None:
                    live.update(live_table(stack, status, directors))
                elif now - last_line > 5.0:
                    last_line = now
                    console.print(live_table(stack, status, directors))
                if dead := stack.procs.dead():
                    raise RuntimeError(f"{dead[0].name} exited unexpectedly; see {dead[0].log_path}")
                wall = now - t0
                if opts.duration_s is not None and wall >= opts.duration_s:
                    break
                if opts.duration_s is None and (done or wall > opts.max_wall_s):
                    break
        finally:
            if live is not None:
                live.stop()
        status = stack.mitm_status() or status
        alerts = stack.alerts()
        detector_figures = stack.detector_metrics()
        auth_failures = stack.auth_failures()
    finally:
        stack.stop()
        for s, h in previous.items():
            signal.signal(s, h)
    summary = build_summary(stack, time.monotonic() - t0, status, directors, alerts)
    summary["detector"] = detector_figures
    summary["auth"]["failures"] = auth_failures
    write_trajectories(stack, opts.log_dir)
    if opts.summary is not None:
        opts.summary.parent.mkdir(parents=True, exist_ok=True)
        opts.summary.write_text(json.dumps(summary, indent=2))
    return summary


def demo_main(argv: list[str]) -> int:
    opts = parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    console = Console(stderr=True)
    try:
        summary = run_demo(opts, console)
    except RuntimeError as exc:
        console.print(f"[red]demo failed:[/red] {exc}")
        return 1
    for vid, v in summary["vehicles"].items():
        console.print(f"{vid} ({v['config']}): mission completed={v['mission_completed']}, "
                      f"telemetry={v['telemetry_published']}, commands={v['commands_received']}")
        for it in v["intersections"]:
            mark = ("   (not passed along the route)" if it["executed"] is None
                    else "" if it["executed"] == it["expected"] else "   <-- deviation")
            console.print(f"   {it['id']}: expected {it['expected']}, executed {it['executed']}{mark}")
    console.print(f"mitm: forwarded={summary['mitm']['forwarded']} modified={summary['mitm']['modified']}")
    auth = summary["auth"]
    failures = {k: v for k, v in auth.get("failures", {}).items() if v}
    console.print(f"auth: {'on' if auth['enabled'] else 'off'} (mitm {auth['mitm']}); rejected as auth: "
                  + (", ".join(f"{svc} {k}={int(n)}" for svc, f in failures.items() for k, n in f.items())
                     or "none"))
    for a in summary["alerts"]:
        why = f"  ({a['suppressed_reason']})" if a.get("suppressed_reason") else ""
        console.print(f"alert {a['status']:<10} {a['kind']:<28} {a['summary']}{why}")
    for key, fig in summary.get("detector", {}).items():
        if not isinstance(fig, dict) or not fig.get("count"):  # e.g. vehicles_tracked: a count, no histogram
            continue
        console.print(f"detector {key}: n={fig['count']} mean={fig['mean'] * 1e3:.3f} ms "
                      f"p50={fig['p50'] * 1e3:.3f} ms p99={fig['p99'] * 1e3:.3f} ms")
    if opts.summary:
        console.print(f"summary written to {opts.summary}")
    return 0


if __name__ == "__main__":
    sys.exit(demo_main(sys.argv[1:]))
