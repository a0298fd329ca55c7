"""``tod bench console``: the operator console in a real headless Chromium against a real detector.

A detector process (``python -m tod_detector``) on loopback is fed by real Zenoh publishers: ``--vehicles``
simulated vans, each driving its own generated mission on the city grid at 10 Hz (telemetry and the
mission GeoJSON). Chromium (the Debian package, ``--headless=new``) is driven over CDP with playwright's
``connect_over_cdp``. Over ``--runs`` page loads it measures, and prints the medians against the targets
of issue 10:

- console first render: navigation start -> the map has drawn every vehicle (target <= 1 s);
- SSE alert delivery: an alert is stored (its ``updated_at``) -> the page received it on the alert stream
  (target <= 500 ms; the alerts are stream gaps made on purpose, one per vehicle);
- JavaScript errors in the page (uncaught exceptions and ``console.error``; target 0);
- works after a detector restart: the detector process is stopped and started again on the same store,
  the page's streams reconnect by themselves and a new alert shows in the feed.

``--json F`` writes the figures. The classes here (:class:`Fleet`, :class:`Chromium`,
:func:`start_detector`) are also what the console's browser test drives.
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import math
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx

from tod_common.zenoh_io import free_port, make_config
from tod_proto import codec, keys, tod_pb2

CHROMIUM = "/usr/bin/chromium"
TARGET_FIRST_RENDER_S = 1.0
TARGET_SSE_MS = 500.0
SIM_DT = 0.1
TOKEN = "bench-console-token"
GAP = 23  #: seqs skipped by :meth:`Fleet.gap` (a count no load-induced loss is likely to make)
#: The demo scenario's vans (vehicle id, drivetrain, mission seed), as ``tod demo`` runs them.
DEMO_VANS = (("van-1", "ev4", 11), ("van-2", "ev1", 12))
_CONFIG = {"ev1": tod_pb2.DRIVETRAIN_CONFIG_EV1, "ev2": tod_pb2.DRIVETRAIN_CONFIG_EV2,
           "ev4": tod_pb2.DRIVETRAIN_CONFIG_EV4}


# -- the detector --------------------------------------------------------------------------------------------
@dataclass
class Detector:
    """A detector process on loopback (REST at :attr:`url`), restartable on the same store and port."""

    endpoint: str
    db: Path
    log: Path
    port: int = field(default_factory=free_port)
    token: str = TOKEN
    extra: tuple[str, ...] = ()
    proc: subprocess.Popen[bytes] | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self, timeout_s: float = 40.0) -> None:
        env = {**os.environ, "TOD_DETECTOR_TOKEN": self.token}
        with self.log.open("ab") as log:  # the child keeps its own descriptor
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "tod_detector", "--connect", self.endpoint, "--api-host", "127.0.0.1",
                 "--api-port", str(self.port), "--db", str(self.db), *self.extra],
                stdout=log, stderr=subprocess.STDOUT, env=env)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"detector exited {self.proc.returncode}: {self.log.read_text()[-3000:]}")
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(f"{self.url}/readyz", timeout=1.0).status_code == 200:
                    return
            time.sleep(0.1)
        self.stop()
        raise RuntimeError(f"detector not ready in {timeout_s:.0f} s: {self.log.read_text()[-3000:]}")

    def stop(self) -> None:
        if self.proc is None:
            return
        self.proc.terminate()
        try:
            self.proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=5)
        self.proc = None


def start_detector(endpoint: str, tmp: Path, *extra: str) -> Detector:
    d = Detector(endpoint, tmp / "alerts.sqlite", tmp / "detector.log", extra=tuple(extra))
    d.start()
    return d


# -- the simulated fleet ---------------------------------------------------------------------------------------
def _dense(route: Sequence[tuple[float, float]], step_m: float = 0.5) -> list[tuple[float, float, float]]:
    """(x, y, heading) every ``step_m`` along the polyline."""
    out: list[tuple[float, float, float]] = []
    for (x0, y0), (x1, y1) in itertools.pairwise(route):
        d = math.hypot(x1 - x0, y1 - y0)
        if d <= 0:
            continue
        h = math.atan2(y1 - y0, x1 - x0)
        n = max(1, int(d / step_m))
        out += [(x0 + (x1 - x0) * k / n, y0 + (y1 - y0) * k / n, h) for k in range(n)]
    x, y = route[-1]
    out.append((x, y, out[-1][2] if out else 0.0))
    return out


@dataclass
class Van:
    vid: str
    config: str
    mission_text: str
    origin: Any
    path: list[tuple[float, float, float]]
    speed_mps: float = 8.0
    seq: int = 0
    s_m: float = 0.0


class Fleet:
    """Vans publishing telemetry at 10 Hz (simulation time = wall time since start) and their missions.

    :meth:`gap` makes the next telemetry sample of a van skip ``n`` seqs: the detector raises an
    ``integrity.stream_gap`` alert for it (a new, known alert on demand)."""

    def __init__(self, endpoint: str, vans: Sequence[tuple[str, str, int]], speed_mps: float = 8.0) -> None:
        from tod_operator_sim.mission import generate_mission, to_geojson

        self.endpoint = endpoint
        self.vans: list[Van] = []
        for vid, config, seed in vans:
            m = generate_mission(seed, vid)
            self.vans.append(Van(vid, config, json.dumps(to_geojson(m)), m.origin, _dense(list(m.route)), speed_mps))
        self._gaps: dict[str, int] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.session: Any = None
        self.t0 = 0.0

    def start(self) -> Fleet:
        import zenoh

        self.session = zenoh.open(make_config("client", connect=[self.endpoint]))
        self.t0 = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="bench-fleet", daemon=True)
        self._thread.start()
        return self

    def gap(self, vid: str, n: int = GAP) -> None:
        with self._lock:
            self._gaps[vid] = n

    def _run(self) -> None:
        tick = 0
        while not self._stop.is_set():
            t = tick * SIM_DT
            if tick % 20 == 0:  # the mission every 2 s (the same mission id again is a no-op for the detector)
                for v in self.vans:
                    self.session.put(keys.vehicle_key(v.vid, keys.MISSION), tod_pb2.Mission(
                        header=codec.header(v.vid, 0, 0.0), geojson=v.mission_text).SerializeToString())
            for v in self.vans:
                with self._lock:
                    skip = self._gaps.pop(v.vid, 0)
                v.seq += 1 + skip
                i = min(len(v.path) - 1, int(v.s_m / 0.5))
                x, y, h = v.path[i]
                moving = i < len(v.path) - 1
                v.s_m += v.speed_mps * SIM_DT if moving else 0.0
                lon, lat = v.origin.to_lonlat(x, y)
                msg = tod_pb2.Telemetry(
                    header=codec.header(v.vid, v.seq, round(t, 3)), latitude_deg=lat, longitude_deg=lon,
                    velocity_mps=v.speed_mps if moving else 0.0, heading_rad=h, battery_soc=0.8,
                    health=tod_pb2.HEALTH_STATUS_OK, config=_CONFIG[v.config])
                self.session.put(keys.vehicle_key(v.vid, keys.TELEMETRY), msg.SerializeToString())
            tick += 1
            delay = self.t0 + tick * SIM_DT - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        if self.session is not None:
            self.session.close()
            self.session = None


# -- the browser -------------------------------------------------------------------------------------------------
class Chromium:
    """Headless Chromium (the Debian package) with a CDP port, driven by playwright's ``connect_over_cdp``."""

    def __init__(self, binary: str = CHROMIUM) -> None:
        self.binary = binary
        self.port = free_port()
        self.profile = Path(tempfile.mkdtemp(prefix="pcads-chromium-"))
        self.proc: subprocess.Popen[bytes] | None = None
        self._pw: Any = None
        self.browser: Any = None

    def start(self, timeout_s: float = 30.0) -> Any:
        if not Path(self.binary).exists():
            raise RuntimeError(f"{self.binary} is missing: `make browser-prometheus` installs the chromium package")
        self.proc = subprocess.Popen(
            [self.binary, "--headless=new", "--no-sandbox", f"--remote-debugging-port={self.port}",
             "--remote-debugging-address=127.0.0.1", f"--user-data-dir={self.profile}", "--no-first-run",
             "--no-default-browser-check", "--disable-gpu", "--disable-dev-shm-usage", "--disable-extensions",
             "--disable-background-networking", "--disable-component-update", "--window-size=1280,800",
             "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"chromium exited {self.proc.returncode}")
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(f"http://127.0.0.1:{self.port}/json/version", timeout=1.0).status_code == 200:
                    break
            time.sleep(0.1)
        else:
            self.stop()
            raise RuntimeError("chromium's DevTools port did not open")
        from playwright.sync_api import sync_playwright

        self._pw = sync_playwright().start()
        self.browser = self._pw.chromium.connect_over_cdp(f"http://127.0.0.1:{self.port}")
        return self.browser

    def page(self) -> Any:
        """A fresh page in a fresh context, 1280x800."""
        context = self.browser.new_context(viewport={"width": 1280, "height": 800})
        return context.new_page()

    def stop(self) -> None:
        with contextlib.suppress(Exception):
            if self.browser is not None:
                self.browser.close()
        with contextlib.suppress(Exception):
            if self._pw is not None:
                self._pw.stop()
        self.browser = self._pw = None
        if self.proc is not None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)
            self.proc = None
        shutil.rmtree(self.profile, ignore_errors=True)


class PageLog:
    """What the page reported: console messages by type and uncaught exceptions."""

    def __init__(self, page: Any) -> None:
        self.console: list[tuple[str, str]] = []
        self.page_errors: list[str] = []
        page.on("console", lambda m: self.console.append((m.type, m.text)))
        page.on("pageerror", lambda e: self.page_errors.append(str(e)))

    @property
    def errors(self) -> list[str]:
        """Uncaught exceptions and console errors (network failures included)."""
        return self.page_errors + [t for kind, t in self.console if kind == "error"]

    def js_errors(self) -> list[str]:
        """Uncaught exceptions and console errors that are not the browser's own network failure reports
        (a refused connection while the detector restarts is logged by Chromium, not by the page)."""
        net = ("Failed to load resource", "net::ERR_")
        return self.page_errors + [t for kind, t in self.console if kind == "error" and not t.startswith(net)]


def wait_for(page: Any, expression: str, timeout_s: float) -> Any:
    """Poll a JS expression in the page until it is truthy; its value (``TimeoutError`` otherwise)."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = page.evaluate(expression)
        if value:
            return value
        if time.monotonic() > deadline:
            raise TimeoutError(f"{expression} stayed falsy for {timeout_s:.1f} s")
        time.sleep(0.02)


def alert_versions(url: str, vid: str) -> dict[str, str]:
    """``{id: updated_at}`` of the stream-gap alerts of ``vid`` stored so far."""
    r = httpx.get(f"{url}/api/v1/alerts", params={"vehicle_id": vid, "kind": "integrity.stream_gap"}, timeout=5)
    return {a["id"]: a["updated_at"] for a in r.json().get("items", [])} if r.status_code == 200 else {}


def gap_alert(url: str, vid: str, known: dict[str, str], n: int = GAP) -> dict[str, Any] | None:
    """The stream-gap alert of ``vid`` that reports the gap of ``n`` made by :meth:`Fleet.gap`, stored (or
    updated: the same minute's gap alert is one alert) since ``known`` (:func:`alert_versions`), if any."""
    r = httpx.get(f"{url}/api/v1/alerts", params={"vehicle_id": vid, "kind": "integrity.stream_gap"}, timeout=5)
    for a in r.json().get("items", []) if r.status_code == 200 else []:
        if known.get(a["id"]) != a["updated_at"] and f"{n} message(s) missing on telemetry" in a["summary"]:
            return dict(a)
    return None


def _iso_ms(iso: str) -> float:
    from datetime import datetime

    return datetime.fromisoformat(iso.replace("Z", "+00:00")).timestamp() * 1000.0


# -- the benchmark ------------------------------------------------------------------------------------------------
@dataclass
class Figures:
    vehicles: int
    runs: int
    first_render_s: list[float] = field(default_factory=list)
    sse_latency_ms: list[float] = field(default_factory=list)
    js_errors: list[str] = field(default_factory=list)
    restart_ok: bool | None = None
    restart_reconnect_s: float | None = None
    notes: list[str] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        med = statistics.median
        fr = med(self.first_render_s) if self.first_render_s else None
        sse = med(self.sse_latency_ms) if self.sse_latency_ms else None
        return {
            "vehicles": self.vehicles, "runs": self.runs,
            "first_render_s": {"median": fr, "samples": [round(x, 4) for x in self.first_render_s],
                               "target": TARGET_FIRST_RENDER_S,
                               "met": fr is not None and fr <= TARGET_FIRST_RENDER_S},
            "sse_alert_latency_ms": {"median": sse, "samples": [round(x, 1) for x in self.sse_latency_ms],
                                     "target": TARGET_SSE_MS, "met": sse is not None and sse <= TARGET_SSE_MS},
            "js_errors": {"count": len(self.js_errors), "messages": self.js_errors[:20], "target": 0,
                          "met": not self.js_errors},
            "after_restart": {"works": self.restart_ok, "reconnect_s": self.restart_reconnect_s,
                              "target": True, "met": bool(self.restart_ok)},
            "notes": self.notes,
        }


def _one_run(chrome: Chromium, det: Detector, fleet: Fleet, n: int, alerts_per_run: int, figs: Figures,
             next_vid: Iterator[str]) -> None:
    page = chrome.page()
    log = PageLog(page)
    try:
        page.goto(f"{det.url}/", wait_until="commit")
        wait_for(page, f"window.pcads && window.pcads.drawnAt[{n}]", 30.0)
        t_drawn = page.evaluate(f"window.pcads.drawnAt[{n}]")
        figs.first_render_s.append(float(t_drawn) / 1000.0)  # performance.now() counts from navigation start
        wait_for(page, "window.pcads.links.alerts === 'live'", 15.0)
        for _ in range(alerts_per_run):
            vid = next(next_vid)
            known = alert_versions(det.url, vid)
            fleet.gap(vid)
            deadline = time.monotonic() + 10
            alert = None
            while alert is None and time.monotonic() < deadline:
                alert = gap_alert(det.url, vid, known)
                time.sleep(0.05)
            if alert is None:
                figs.notes.append(f"no stream-gap alert for {vid}")
                continue
            # this version of the alert (an earlier one of the same minute may have been received before)
            want = _iso_ms(alert["updated_at"])
            got = wait_for(page, f"window.pcads.received.find(r => r.id === {json.dumps(alert['id'])} "
                                 f"&& Math.abs(Date.parse(r.updated_at) - {want}) < 1)", 10.0)
            figs.sse_latency_ms.append(float(got["at_ms"]) - want)
            time.sleep(0.3)
        figs.js_errors += log.js_errors()
    finally:
        page.context.close()


def _restart(chrome: Chromium, det: Detector, fleet: Fleet, figs: Figures, vid: str) -> None:
    page = chrome.page()
    log = PageLog(page)
    try:
        page.goto(f"{det.url}/")
        wait_for(page, "window.pcads && window.pcads.links.alerts === 'live'", 20.0)
        det.stop()
        wait_for(page, "window.pcads.links.alerts !== 'live'", 20.0)
        t0 = time.monotonic()
        det.start()
        wait_for(page, "window.pcads.links.alerts === 'live' && window.pcads.links.vehicles === 'live'", 60.0)
        figs.restart_reconnect_s = round(time.monotonic() - t0, 2)
        known = alert_versions(det.url, vid)
        time.sleep(1.0)  # the fleet's stream is re-established with the new process
        fleet.gap(vid)
        deadline = time.monotonic() + 15
        alert = None
        while alert is None and time.monotonic() < deadline:
            alert = gap_alert(det.url, vid, known)
            time.sleep(0.1)
        if alert is None:
            figs.restart_ok = False
            figs.notes.append("no alert raised after the restart")
            return
        selector = f'#feed li[data-id="{alert["id"]}"]'
        try:
            page.wait_for_selector(selector, timeout=10_000)
            figs.restart_ok = True
        except Exception:
            figs.restart_ok = False
            figs.notes.append("the alert raised after the restart did not show in the feed")
        figs.js_errors += log.js_errors()
    finally:
        page.context.close()


def run(n: int, runs: int, alerts_per_run: int, restart: bool, progress: Any = None) -> Figures:
    import zenoh

    figs = Figures(n, runs)
    tmp = Path(tempfile.mkdtemp(prefix="pcads-bench-console-"))
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router: Any = zenoh.open(make_config("router", listen=[endpoint]))
    vans = [(f"veh-{i:03d}", ("ev1", "ev2", "ev4")[i % 3], 100 + i) for i in range(n)]
    fleet = Fleet(endpoint, vans)
    det = Detector(endpoint, tmp / "alerts.sqlite", tmp / "detector.log",
                   extra=("--max-vehicles", str(max(100, 2 * n))))
    chrome = Chromium()
    steps = runs + (1 if restart else 0) + 1

    def tick(what: str) -> None:
        if progress is not None:
            progress(what, steps)

    try:
        det.start()
        fleet.start()
        chrome.start()
        tick("detector, fleet and chromium up")
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:  # every vehicle known to the detector, with its mission
            items = httpx.get(f"{det.url}/api/v1/vehicles", timeout=5).json()["items"]
            if sum(1 for v in items if v.get("mission_id")) >= n:
                break
            time.sleep(0.2)
        cycle = iter([v[0] for v in vans] * 1000)
        for r in range(runs):
            _one_run(chrome, det, fleet, n, alerts_per_run, figs, cycle)
            tick(f"run {r + 1}/{runs}")
        if restart:
            _restart(chrome, det, fleet, figs, vans[-1][0])
            tick("restart")
    finally:
        chrome.stop()
        fleet.stop()
        det.stop()
        router.close()
        shutil.rmtree(tmp, ignore_errors=True)
    return figs


def report(figs: Figures) -> str:
    j = figs.to_json()

    def mark(ok: bool) -> str:
        return "met" if ok else "MISSED"

    fr, sse, err, rs = j["first_render_s"], j["sse_alert_latency_ms"], j["js_errors"], j["after_restart"]
    lines = [
        f"console benchmark: {figs.vehicles} vehicles on loopback, headless Chromium, {figs.runs} page loads",
        f"  first render (navigation -> map with {figs.vehicles} vehicles): median "
        + (f"{fr['median']:.3f} s" if fr["median"] is not None else "n/a")
        + f"  (target <= {TARGET_FIRST_RENDER_S:g} s: {mark(fr['met'])})",
        "  SSE alert delivery (stored -> received in the page): median "
        + (f"{sse['median']:.0f} ms over {len(sse['samples'])} alerts" if sse["median"] is not None else "n/a")
        + f"  (target <= {TARGET_SSE_MS:g} ms: {mark(sse['met'])})",
        f"  JavaScript errors: {err['count']}  (target 0: {mark(err['met'])})",
        "  works after a detector restart: "
        + ("not run" if rs["works"] is None else
           f"{'yes' if rs['works'] else 'NO'} (streams live again {rs['reconnect_s']} s after the new process started)"
           if rs["reconnect_s"] is not None else "NO")
        + ("" if rs["works"] is None else f"  ({mark(rs['met'])})"),
    ]
    lines += [f"  note: {n}" for n in figs.notes]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="tod bench console", description=__doc__.split("\n\n")[0])
    p.add_argument("--vehicles", type=int, default=100, help="simulated vehicles (default 100)")
    p.add_argument("--runs", type=int, default=5, help="page loads measured (default 5)")
    p.add_argument("--alerts", type=int, default=4, help="alerts timed per page load (default 4)")
    p.add_argument("--no-restart", action="store_true", help="skip the detector-restart check")
    p.add_argument("--json", type=Path, help="write the figures as JSON to this file")
    args = p.parse_args(list(argv) if argv is not None else None)
    if args.vehicles < 1 or args.runs < 1 or args.alerts < 1:
        p.error("--vehicles, --runs and --alerts must be >= 1")
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    console = Console(stderr=True)
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=console, transient=True) as bar:
        task = bar.add_task("starting", total=None)

        def progress(what: str, total: int) -> None:
            bar.update(task, description=what, total=total, advance=1)

        try:
            figs = run(args.vehicles, args.runs, args.alerts, not args.no_restart, progress)
        except RuntimeError as exc:
            console.print(f"[red]tod bench console: {exc}[/red]")
            return 2
    print(report(figs))
    if args.json:
        args.json.write_text(json.dumps(figs.to_json(), indent=2) + "\n", encoding="utf-8")
        print(f"figures written to {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
