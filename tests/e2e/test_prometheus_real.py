"""A real Prometheus (the Debian package's, as the stack runs it) scraping a running demo.

``tod demo --no-live`` runs the real services on loopback; Prometheus runs with
deploy/prometheus/prometheus.yml as shipped, except what a test on loopback must change:
every target is rewritten to the demo's port of the same service (the job names are the
compose services, as in the file), the rule files are given by absolute path (Prometheus
resolves them against the configuration's directory, so this is the same file), and the
intervals are shortened (scrape and evaluation every second). The test then

- waits until every target of the file is up;
- drives what the demo does not do by itself (the demo plays its attack scenario on van-1):
  malformed messages to every service, REST writes without a token, an attack on van-2 armed
  once Prometheus is scraping, REST reads of the alerts, and a webhook receiver that is down
  (the detector's ``TOD_DETECTOR_WEBHOOK_URLS`` pointing at a closed loopback port);
- checks that every panel query of the provisioned Grafana dashboard returns data through the
  HTTP API (``/api/v1/query``; Grafana's built-in variables expanded as Grafana would for the
  dashboard's default range), that every metric the dashboard and the rules name is one the
  running services export, and that Prometheus evaluates every rule of rules.yml without an
  error, with the alerts of what the test provoked firing and those of a broken stack silent.
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import httpx
import pytest
import yaml
import zenoh

from tod_common.zenoh_io import free_port, make_config
from tod_proto import keys

pytestmark = pytest.mark.e2e

ROOT = Path(__file__).resolve().parents[2]
PROMETHEUS_FILE = ROOT / "deploy" / "prometheus" / "prometheus.yml"
DASHBOARD_DIR = ROOT / "deploy" / "grafana" / "dashboards"
SCRAPE_S = 1
TIME_SCALE = 10.0
#: Metrics only a PostgreSQL alert store registers (the demo's store is SQLite).
NOT_IN_A_SQLITE_DEMO = re.compile(r"tod_detector_alerts_(store_up|store_reconnects|spool_\w+)")
#: Alerts the test provokes: they must fire.
PROVOKED = {"PcadsInputRejected", "PcadsRestAuthFailures", "PcadsMitmAttackActive", "PcadsMitmTrafficModified",
            "PcadsCriticalAlert", "PcadsWebhookAlertsDropped"}
#: Provoked alerts with a `for` longer than the test: they must be pending (or firing).
PROVOKED_PENDING = {"PcadsWebhookReceiverFailing"}
#: Alerts (without a `for`) of a broken stack: they must stay silent while the demo runs.
HEALTHY_STACK_SILENT = {"PcadsDetectorInternalErrors", "PcadsAlertStoreWriteFailing", "PcadsServiceInternalErrors",
                        "PcadsRestWritesUnauthenticated", "PcadsAlertsLost", "PcadsAlertStorePruneFailing",
                        "PcadsDetectorResidualResets"}
GARBAGE = b"\xff\xff\xff\xff not a protobuf message"


def _deploy_checks() -> ModuleType:
    """tests/deploy/test_deploy_compose.py's helpers: the PromQL name parser, the exported-metric scan."""
    name = "pcads_deploy_compose_checks"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, ROOT / "tests" / "deploy" / "test_deploy_compose.py")
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]


# ---------------------------------------------------------------------------------------------
# the demo and Prometheus
# ---------------------------------------------------------------------------------------------


@dataclass
class Demo:
    proc: subprocess.Popen[bytes]
    log_dir: Path
    info: dict[str, Any]  # pids.json: the Zenoh endpoint, the REST and /metrics URLs

    def logs(self) -> str:
        return "".join(f"\n--- {p.name}\n" + p.read_text(errors="replace")[-2000:]
                       for p in sorted(self.log_dir.glob("*.log")))


def start_demo(tmp: Path) -> Demo:
    log_dir = tmp / "demo"
    # the detector's webhook sender posts to a receiver that is down (nothing listens on the port), retrying fast
    env = {**os.environ, "TOD_DETECTOR_WEBHOOK_URLS": json.dumps([f"http://127.0.0.1:{free_port()}"]),
           "TOD_DETECTOR_WEBHOOK_BACKOFF_S": "0.1", "TOD_DETECTOR_WEBHOOK_MAX_ATTEMPTS": "3"}
    with (tmp / "demo.out").open("wb") as out:  # the child keeps its own descriptor
        proc = subprocess.Popen(
            [sys.executable, "-m", "tod_cli.main", "demo", "--no-live", "--time-scale", str(TIME_SCALE),
             "--duration", "150", "--log-dir", str(log_dir)],
            stdout=out, stderr=subprocess.STDOUT, env=env)
    pids = log_dir / "pids.json"
    deadline = time.monotonic() + 60
    while not pids.exists():
        assert proc.poll() is None, (tmp / "demo.out").read_text(errors="replace")[-3000:]
        assert time.monotonic() < deadline, "the demo did not start its services"
        time.sleep(0.2)
    time.sleep(0.2)  # written in one go, but let the writer finish
    demo = Demo(proc, log_dir, json.loads(pids.read_text()))
    assert demo.info["detector_api"], "the demo runs without a detector"
    return demo


def stop(proc: subprocess.Popen[bytes], sig: int = signal.SIGTERM, timeout_s: float = 30.0) -> None:
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


def loopback_config(demo_metrics: dict[str, str], prometheus_port: int) -> dict[str, Any]:
    """deploy/prometheus/prometheus.yml with its targets on the demo's loopback ports (see the module doc)."""
    conf: dict[str, Any] = yaml.safe_load(PROMETHEUS_FILE.read_text(encoding="utf-8"))
    conf["global"].update(scrape_interval=f"{SCRAPE_S}s", scrape_timeout=f"{SCRAPE_S}s",
                          evaluation_interval=f"{SCRAPE_S}s")
    conf["rule_files"] = [str((PROMETHEUS_FILE.parent / f).resolve()) for f in conf.get("rule_files", [])]
    assert conf["rule_files"], "prometheus.yml loads no rule files"
    for sc in conf["scrape_configs"]:
        job = sc["job_name"]
        if job == "prometheus":
            target = f"127.0.0.1:{prometheus_port}"
        else:
            assert job in demo_metrics, f"job {job}: the demo runs no such service ({sorted(demo_metrics)})"
            url = httpx.URL(demo_metrics[job])
            assert url.path == sc.get("metrics_path", "/metrics"), f"{job}: the demo serves {url}"
            target = f"{url.host}:{url.port}"
        assert len(sc["static_configs"]) == 1 and len(sc["static_configs"][0]["targets"]) == 1, job
        sc["static_configs"][0]["targets"] = [target]
    return conf


@dataclass
class Prometheus:
    proc: subprocess.Popen[bytes]
    url: str
    log: Path
    config: dict[str, Any]

    def api(self, path: str, **params: str) -> Any:
        r = httpx.get(f"{self.url}/api/v1/{path}", params=params, timeout=10)
        body = r.json()
        assert r.status_code == 200 and body["status"] == "success", (path, params, r.status_code, body)
        return body["data"]


def start_prometheus(tmp: Path, demo: Demo) -> Prometheus:
    binary = shutil.which("prometheus")
    if binary is None:
        pytest.fail("prometheus is not installed: run `make browser-prometheus` (Debian package `prometheus`)")
    port = free_port()
    config = loopback_config(demo.info["metrics"], port)
    (tmp / "prometheus.yml").write_text(yaml.safe_dump(config, sort_keys=False), encoding="utf-8")
    log = tmp / "prometheus.log"
    with log.open("wb") as out:
        proc = subprocess.Popen(
            [binary, f"--config.file={tmp / 'prometheus.yml'}", f"--storage.tsdb.path={tmp / 'tsdb'}",
             f"--web.listen-address=127.0.0.1:{port}", "--log.level=warn"],
            stdout=out, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 30
    while True:
        assert proc.poll() is None, log.read_text(errors="replace")[-3000:]
        try:
            if httpx.get(f"{url}/-/ready", timeout=2).status_code == 200:
                return Prometheus(proc, url, log, config)
        except httpx.HTTPError:
            pass
        assert time.monotonic() < deadline, "Prometheus did not become ready\n" + log.read_text(errors="replace")
        time.sleep(0.2)


def wait_for(what: str, check: Callable[[], str | None], timeout_s: float, demo: Demo) -> None:
    """Poll ``check`` (None = done, else what is missing) until done; fail with its last answer."""
    deadline = time.monotonic() + timeout_s
    while True:
        missing = check()
        if missing is None:
            return
        assert demo.proc.poll() is None, f"the demo exited while waiting for {what}" + demo.logs()
        if time.monotonic() > deadline:
            pytest.fail(f"{what}: {missing}")
        time.sleep(0.5)


# ---------------------------------------------------------------------------------------------
# what the demo does not do by itself
# ---------------------------------------------------------------------------------------------


def inject_bad_input(endpoint: str, n: int) -> None:
    """Malformed messages to every service: detector and operator-sim (telemetry), the relay (telemetry/raw),
    vehicle-sim (cmd/vehicle). Each is rejected (reason malformed) and counted."""
    session = zenoh.open(make_config("client", connect=[endpoint]))
    try:
        for stream in (keys.TELEMETRY, keys.TELEMETRY_RAW, keys.CMD_VEHICLE):
            for _ in range(n):
                session.put(keys.vehicle_key("van-1", stream), GARBAGE)
        time.sleep(0.5)  # let the puts leave before the session closes
    finally:
        session.close()


def refused_writes(demo: Demo, n: int) -> None:
    """REST writes without a bearer token, to the relay and the detector: 401 each, counted."""
    for _ in range(n):
        for url in (f"{demo.info['mitm_api']}/api/v1/attacks", f"{demo.info['detector_api']}/api/v1/silences"):
            assert httpx.post(url, json={}, timeout=5).status_code == 401, url


def provoke(demo: Demo) -> None:
    """What the demo does not do by itself, in two bursts: the first makes the labelled series exist, the second
    (once they have been scraped) is what the rules' increase() sees."""
    inject_bad_input(demo.info["zenoh"], 5)
    refused_writes(demo, 3)
    attack_van_2(demo)
    assert httpx.get(f"{demo.info['detector_api']}/api/v1/alerts", timeout=5).status_code == 200
    time.sleep(3 * SCRAPE_S)
    inject_bad_input(demo.info["zenoh"], 20)
    refused_writes(demo, 10)


def attack_van_2(demo: Demo) -> None:
    """A non-stealth steering bias on van-2 (the scenario drives it clean), armed with the run's token."""
    token = (demo.log_dir / "mitm-token").read_text().strip()
    r = httpx.post(f"{demo.info['mitm_api']}/api/v1/attacks", timeout=5, headers={"Authorization": f"Bearer {token}"},
                   json={"vehicle_id": "van-2", "profile": "bias", "magnitude_deg": 40.0, "duration_s": 20.0,
                         "trigger": {"kind": "now"}, "stealth": False})
    assert r.status_code in (200, 201), r.text


# ---------------------------------------------------------------------------------------------
# the dashboard's queries
# ---------------------------------------------------------------------------------------------


def dashboards() -> list[dict[str, Any]]:
    found = sorted(DASHBOARD_DIR.glob("*.json"))
    assert found, f"no dashboard in {DASHBOARD_DIR}"
    return [json.loads(p.read_text(encoding="utf-8")) for p in found]


def duration_s(text: str) -> float:
    units = {"ms": 0.001, "s": 1, "m": 60, "h": 3600, "d": 86400}
    m = re.fullmatch(r"(\d+)(ms|s|m|h|d)", text)
    assert m, f"not a duration: {text}"
    return int(m.group(1)) * units[m.group(2)]


def grafana_variables(dash: dict[str, Any], scrape_s: int, max_data_points: int = 1000) -> dict[str, str]:
    """Grafana's built-in variables for the dashboard's default range (now-<range> to now), as the Prometheus
    datasource computes them with its scrape interval (jsonData.timeInterval) as the minimum interval."""
    m = re.fullmatch(r"now-(\w+)", dash["time"]["from"])
    assert m and dash["time"]["to"] == "now", dash["time"]
    range_s = duration_s(m.group(1))
    interval_s = max(scrape_s, math.ceil(range_s / max_data_points))
    rate_s = max(interval_s + scrape_s, 4 * scrape_s)
    return {"__rate_interval": f"{rate_s}s", "__interval": f"{interval_s}s", "__interval_ms": str(interval_s * 1000),
            "__range": f"{int(range_s)}s", "__range_s": str(int(range_s)), "__range_ms": str(int(range_s * 1000))}


def expand(expr: str, variables: dict[str, str]) -> str:
    out = re.sub(r"\$\{(\w+)\}|\$(\w+)", lambda m: variables.get(m.group(1) or m.group(2), m.group(0)), expr)
    assert "$" not in out, f"a Grafana variable this test does not know how to expand: {expr}"
    return out


def panel_queries(variables: Callable[[dict[str, Any]], dict[str, str]]) -> list[tuple[str, str, str]]:
    """(dashboard, panel title / refId, expanded PromQL) of every panel query."""
    out = []
    for dash in dashboards():
        assert not dash.get("templating", {}).get("list"), "dashboard variables: expand them here"
        names = variables(dash)

        def walk(panels: list[dict[str, Any]]) -> Iterator[dict[str, Any]]:
            for p in panels:
                yield p
                yield from walk(p.get("panels", []))

        for panel in walk(dash["panels"]):
            for t in panel.get("targets", []):
                out.append((dash["title"], f"{panel['title']} / {t['refId']}", expand(t["expr"], names)))
    return out


def no_data(prom: Prometheus, expr: str) -> str | None:
    """None if the instant query returns at least one finite value, else what it returned."""
    data = prom.api("query", query=expr)
    values = [data["result"][1]] if data["resultType"] == "scalar" else [s["value"][1] for s in data["result"]]
    return None if any(math.isfinite(float(v)) for v in values) else f"{data['resultType']} {data['result']}"


# ---------------------------------------------------------------------------------------------
# the test
# ---------------------------------------------------------------------------------------------


JOBS = {"detector", "mitm-proxy", "vehicle-sim", "operator-sim", "prometheus"}


def targets_down(prom: Prometheus) -> str | None:
    targets = prom.api("targets", state="active")["activeTargets"]
    health = {t["labels"]["job"]: t["health"] for t in targets}
    bad = {j: health.get(j, "missing") for j in JOBS if health.get(j) != "up"}
    return None if not bad else str(bad)


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Demo, Prometheus]]:
    """The demo, Prometheus scraping it (every target up), and what the test provokes (see :func:`provoke`)."""
    tmp = tmp_path_factory.mktemp("prometheus-real")
    demo = start_demo(tmp)
    try:
        prom = start_prometheus(tmp, demo)
        try:
            wait_for("every target up", lambda: targets_down(prom), 30, demo)
            provoke(demo)
            yield demo, prom
        finally:
            stop(prom.proc)
    finally:
        stop(demo.proc, signal.SIGINT)


def test_every_target_of_the_shipped_config_is_up(stack: tuple[Demo, Prometheus]) -> None:
    demo, prom = stack
    assert {sc["job_name"] for sc in prom.config["scrape_configs"]} == JOBS
    wait_for("every target up", lambda: targets_down(prom), 10, demo)


def test_every_dashboard_panel_query_returns_data(stack: tuple[Demo, Prometheus]) -> None:
    demo, prom = stack
    queries = panel_queries(lambda dash: grafana_variables(dash, SCRAPE_S))
    assert len(queries) >= 30, queries  # every panel of pcads.json

    def empty() -> str | None:
        missing = [f"{where}: {expr} -> {got}" for _, where, expr in queries if (got := no_data(prom, expr))]
        return None if not missing else "\n".join(["panel queries without data:", *missing])

    wait_for("every panel query returns data", empty, 60, demo)


def live_metric_names(urls: dict[str, str]) -> set[str]:
    """Every sample name the running services expose, including families without a child yet."""
    names: set[str] = set()
    suffixes = {"counter": ("_total", "_created"), "histogram": ("_bucket", "_count", "_sum", "_created"),
                "summary": ("", "_count", "_sum", "_created"), "gauge": ("",), "info": ("_info",), "untyped": ("",)}
    for url in urls.values():
        text = httpx.get(url, timeout=5).text
        for line in text.splitlines():
            if line.startswith("# TYPE "):
                _, _, family, kind = line.split()
                base = family.removesuffix("_total") if kind == "counter" else family
                names |= {base + s for s in suffixes.get(kind, ("",))}
            elif line and not line.startswith("#"):
                names.add(re.split(r"[{\s]", line, maxsplit=1)[0])
    return names


def test_dashboard_and_rules_name_only_metrics_the_running_services_export(stack: tuple[Demo, Prometheus]) -> None:
    demo, prom = stack
    checks = _deploy_checks()
    live = live_metric_names(demo.info["metrics"]) | {"up"}
    named: dict[str, str] = {}
    for _, where, expr in panel_queries(lambda dash: grafana_variables(dash, SCRAPE_S)):
        named.update({m: where for m in checks.parse_promql(expr)[0]})
    for path in prom.config["rule_files"]:
        for group in yaml.safe_load(Path(path).read_text(encoding="utf-8"))["groups"]:
            for rule in group["rules"]:
                named.update({m: rule.get("alert", rule.get("record")) for m in checks.parse_promql(rule["expr"])[0]})
    exported = checks.exported_metrics()
    problems = []
    for name, where in sorted(named.items()):
        if name in live:
            continue
        if NOT_IN_A_SQLITE_DEMO.fullmatch(name.removesuffix("_total")) and name in exported.names:
            assert exported.names[name].source.name == "store_postgres.py", name
            continue
        problems.append(f"{where}: {name} is not exported by the running services")
    assert not problems, "\n".join(problems)


def test_prometheus_evaluates_every_rule_and_fires_what_the_test_provoked(stack: tuple[Demo, Prometheus]) -> None:
    demo, prom = stack
    defined = {rule["alert"] for path in prom.config["rule_files"]
               for group in yaml.safe_load(Path(path).read_text(encoding="utf-8"))["groups"]
               for rule in group["rules"] if "alert" in rule}
    assert defined >= PROVOKED | PROVOKED_PENDING | HEALTHY_STACK_SILENT

    def not_yet() -> str | None:
        rules = [r for g in prom.api("rules")["groups"] for r in g["rules"] if r["type"] == "alerting"]
        loaded = {r["name"] for r in rules}
        problems = [f"rules loaded: {sorted(loaded)} != {sorted(defined)}"] if loaded != defined else []
        problems += [f"{r['name']}: health {r['health']} {r.get('lastError', '')}"
                     for r in rules if r["health"] != "ok"]
        states = {(a["labels"]["alertname"], a["state"]) for a in prom.api("alerts")["alerts"]}
        firing = {name for name, state in states if state == "firing"}
        problems += [f"{name} is not firing" for name in sorted(PROVOKED - firing)]
        problems += [f"{name} is not pending" for name in sorted(PROVOKED_PENDING - {name for name, _ in states})]
        return "; ".join(problems) or None

    wait_for("the provoked alerts firing", not_yet, 60, demo)
    alerts = prom.api("alerts")["alerts"]
    firing = {a["labels"]["alertname"]: a for a in alerts if a["state"] in ("firing", "pending")}
    assert not HEALTHY_STACK_SILENT & set(firing), [firing[n] for n in HEALTHY_STACK_SILENT & set(firing)]
    rejected = {(a["labels"]["job"], a["labels"]["reason"]) for a in alerts
                if a["labels"]["alertname"] == "PcadsInputRejected"}
    assert {job for job, _ in rejected} == {"detector", "mitm-proxy", "vehicle-sim", "operator-sim"}, rejected
