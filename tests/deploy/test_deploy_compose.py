"""deploy/: the Docker stack, checked without a Docker engine.

No engine runs on the development machines, so the compose file is validated
against the compose-spec schema and every cross-reference is checked against the
real thing: mounted files exist, healthchecks and depends_on agree, the service
commands parse with the services' own CLIs and settings, the zenohd config parses
with the Zenoh binding of the same version, Prometheus scrapes what compose runs
(promtool check config), and every metric a Grafana panel queries is one that
the services' code really exports; the security wiring: mutual TLS between every
service and zenohd, the router's access control equal to the code's, the certificates,
SecOC key file and REST tokens as compose secrets, Grafana's password from the
environment.
"""

from __future__ import annotations

import ast
import importlib
import importlib.metadata
import importlib.util
import inspect
import json
import logging
import os
import pkgutil
import re
import shutil
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import yaml
import zenoh
from prometheus_client import CollectorRegistry

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy"
COMPOSE_FILE = DEPLOY / "docker-compose.yml"
ZENOHD_CONFIG = DEPLOY / "zenoh" / "zenohd.json5"
PROMETHEUS_FILE = DEPLOY / "prometheus" / "prometheus.yml"
DATASOURCES_FILE = DEPLOY / "grafana" / "provisioning" / "datasources" / "prometheus.yml"
PROVIDERS_FILE = DEPLOY / "grafana" / "provisioning" / "dashboards" / "dashboards.yml"
DASHBOARD_FILE = DEPLOY / "grafana" / "dashboards" / "pcads.json"

ZENOHD_ENDPOINT = "tls/zenohd:7447"
# Series Prometheus itself attaches to every scrape (allowed in panels without a service exporting them).
PROMETHEUS_SERIES = {"up"}
TARGET_LABELS = {"job", "instance"}


# ---------------------------------------------------------------------------------------------
# loading and small parsers
# ---------------------------------------------------------------------------------------------


def load_yaml(path: Path) -> Any:
    with path.open(encoding="utf-8") as f:
        return yaml.safe_load(f)


@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    doc = load_yaml(COMPOSE_FILE)
    assert isinstance(doc, dict) and isinstance(doc.get("services"), dict), "no services in compose file"
    return doc


@pytest.fixture(scope="module")
def services(compose: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return compose["services"]


def python_services(services: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """The services built from deploy/Dockerfile (the monorepo's Python services)."""
    return {name: svc for name, svc in services.items() if "build" in svc}


def command_of(svc: dict[str, Any]) -> list[str]:
    cmd = svc.get("command")
    assert isinstance(cmd, list) and all(isinstance(c, str) for c in cmd), (
        f"command must be an exec-form list of strings, got {cmd!r}"
    )
    return cmd


def module_of(cmd: list[str]) -> str:
    assert cmd[:2] == ["python", "-m"] and len(cmd) > 2, f"expected `python -m <module> ...`, got {cmd[:3]}"
    return cmd[2]


def flag_values(cmd: list[str], flag: str) -> list[str]:
    out = []
    for i, arg in enumerate(cmd):
        if arg == flag:
            assert i + 1 < len(cmd), f"{flag} without a value"
            out.append(cmd[i + 1])
        elif arg.startswith(flag + "="):
            out.append(arg.split("=", 1)[1])
    return out


def metrics_port(cmd: list[str]) -> int:
    """The port serving /metrics: --metrics-port for the simulators, the REST port otherwise."""
    for flag in ("--metrics-port", "--api-port"):
        values = flag_values(cmd, flag)
        if values:
            assert len(values) == 1, f"{flag} given twice"
            return int(values[0])
    raise AssertionError(f"no --metrics-port or --api-port in {cmd}")


@dataclass(frozen=True)
class Port:
    host_ip: str
    published: int
    target: int


def published_ports(svc: dict[str, Any]) -> list[Port]:
    out = []
    for entry in svc.get("ports", []):
        if isinstance(entry, dict):
            out.append(Port(str(entry.get("host_ip", "0.0.0.0")), int(entry["published"]), int(entry["target"])))
            continue
        spec = str(entry).split("/", 1)[0]
        parts = spec.rsplit(":", 2)
        if len(parts) == 3:
            out.append(Port(parts[0], int(parts[1]), int(parts[2])))
        elif len(parts) == 2:
            out.append(Port("0.0.0.0", int(parts[0]), int(parts[1])))
        else:
            out.append(Port("0.0.0.0", int(parts[0]), int(parts[0])))
    return out


@dataclass(frozen=True)
class Mount:
    source: str
    target: str
    bind: bool


def mounts(svc: dict[str, Any]) -> list[Mount]:
    out = []
    for entry in svc.get("volumes", []):
        if isinstance(entry, dict):
            out.append(Mount(str(entry["source"]), str(entry["target"]), entry.get("type") == "bind"))
            continue
        source, target = str(entry).split(":")[:2]
        out.append(Mount(source, target, source.startswith((".", "/", "~"))))
    return out


def mount_source_for(svc: dict[str, Any], target: str) -> Path:
    """The host path (under deploy/) bind-mounted at ``target`` or at a parent of it."""
    for m in mounts(svc):
        if m.bind and (target == m.target or target.startswith(m.target.rstrip("/") + "/")):
            rest = target[len(m.target) :].lstrip("/")
            return (DEPLOY / m.source / rest).resolve()
    raise AssertionError(f"nothing is mounted at {target}")


def healthcheck_urls(svc: dict[str, Any]) -> list[str]:
    return re.findall(r"https?://[^\s'\"]+", " ".join(map(str, svc["healthcheck"]["test"])))


def url_port(url: str) -> int:
    m = re.match(r"https?://[^/:]+:(\d+)", url)
    assert m, f"no explicit port in {url}"
    return int(m.group(1))


def check_jsonschema_bin() -> str:
    beside = Path(sys.executable).with_name("check-jsonschema")
    found = str(beside) if beside.exists() else shutil.which("check-jsonschema")
    assert found, "check-jsonschema is not installed (it is pinned in requirements/constraints.txt)"
    return found


# ---------------------------------------------------------------------------------------------
# (1) compose-spec schema
# ---------------------------------------------------------------------------------------------


def run_compose_schema(path: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [check_jsonschema_bin(), "--builtin-schema", "vendor.compose-spec", str(path)],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )


def test_compose_file_validates_against_the_compose_spec() -> None:
    res = run_compose_schema(COMPOSE_FILE)
    assert res.returncode == 0, res.stdout + res.stderr


def test_compose_spec_check_rejects_a_broken_file(tmp_path: Path) -> None:
    """The schema check is not vacuous: a misspelt healthcheck key fails it."""
    broken = COMPOSE_FILE.read_text(encoding="utf-8").replace("start_period:", "start_perod:", 1)
    assert broken != COMPOSE_FILE.read_text(encoding="utf-8")
    path = tmp_path / "docker-compose.yml"
    path.write_text(broken, encoding="utf-8")
    res = run_compose_schema(path)
    assert res.returncode != 0, "check-jsonschema accepted an invalid compose file"
    assert "start_perod" in res.stdout + res.stderr, res.stdout + res.stderr


# ---------------------------------------------------------------------------------------------
# (2) references inside the compose file
# ---------------------------------------------------------------------------------------------


def test_stack_has_the_designed_services(services: dict[str, dict[str, Any]]) -> None:
    assert set(services) == {
        "zenohd",
        "vehicle-sim",
        "operator-sim",
        "mitm-proxy",
        "detector",
        "prometheus",
        "grafana",
    }
    assert set(python_services(services)) == {"vehicle-sim", "operator-sim", "mitm-proxy", "detector"}


def test_every_service_has_a_healthcheck_and_a_restart_policy(services: dict[str, dict[str, Any]]) -> None:
    for name, svc in services.items():
        hc = svc.get("healthcheck")
        assert isinstance(hc, dict), f"{name}: no healthcheck"
        assert not hc.get("disable", False), f"{name}: healthcheck disabled"
        test = hc.get("test")
        assert isinstance(test, list) and test[0] in ("CMD", "CMD-SHELL") and len(test) > 1, (
            f"{name}: healthcheck test must be a CMD/CMD-SHELL list, got {test!r}"
        )
        assert svc.get("restart") in ("always", "unless-stopped", "on-failure"), f"{name}: no restart policy"


def test_depends_on_targets_exist_and_are_healthchecked(services: dict[str, dict[str, Any]]) -> None:
    for name, svc in services.items():
        deps = svc.get("depends_on", {})
        assert isinstance(deps, dict), f"{name}: depends_on must use the long form with a condition"
        for dep, spec in deps.items():
            assert dep in services, f"{name} depends on unknown service {dep}"
            assert dep != name
            cond = spec.get("condition")
            assert cond in ("service_started", "service_healthy", "service_completed_successfully")
            if cond == "service_healthy":
                assert "healthcheck" in services[dep], f"{name} waits for {dep} to be healthy, it has no healthcheck"


def test_startup_order(services: dict[str, dict[str, Any]]) -> None:
    """Python services wait for a healthy router, Grafana for a healthy Prometheus, no cycles."""
    for name in python_services(services):
        assert services[name]["depends_on"]["zenohd"]["condition"] == "service_healthy", name
    assert services["grafana"]["depends_on"]["prometheus"]["condition"] == "service_healthy"
    for name in python_services(services):
        assert name in services["prometheus"].get("depends_on", {}), f"prometheus does not wait for {name}"

    state: dict[str, str] = {}

    def visit(n: str, path: list[str]) -> None:
        assert state.get(n) != "open", f"depends_on cycle: {' -> '.join([*path, n])}"
        if state.get(n) == "done":
            return
        state[n] = "open"
        for dep in services[n].get("depends_on", {}):
            visit(dep, [*path, n])
        state[n] = "done"

    for n in services:
        visit(n, [])


def test_mounted_host_paths_and_named_volumes_exist(compose: dict[str, Any]) -> None:
    declared = set((compose.get("volumes") or {}).keys())
    used = set()
    for name, svc in compose["services"].items():
        for m in mounts(svc):
            if m.bind:
                assert not Path(m.source).is_absolute(), f"{name}: absolute host path {m.source}"
                assert (DEPLOY / m.source).exists(), f"{name}: mounted host path {m.source} does not exist"
            else:
                assert m.source in declared, f"{name}: volume {m.source} is not declared"
                used.add(m.source)
    assert used == declared, f"declared but unused volumes: {declared - used}"
    assert any(m.target == "/data" and not m.bind for m in mounts(compose["services"]["detector"]))
    db = flag_values(command_of(compose["services"]["detector"]), "--db")
    assert len(db) == 1 and db[0].startswith("/data/"), "the detector's SQLite file must live on its volume"


def dockerfile_lines(path: Path) -> list[str]:
    text = re.sub(r"\\\n", " ", path.read_text(encoding="utf-8"))
    return [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.strip().startswith("#")]


def test_build_context_and_dockerfile(services: dict[str, dict[str, Any]]) -> None:
    builds = {json.dumps(svc["build"], sort_keys=True) for svc in python_services(services).values()}
    assert len(builds) == 1, "all Python services must be built from the one Dockerfile"
    images = {svc.get("image") for svc in python_services(services).values()}
    assert len(images) == 1 and None not in images, "all Python services must share one tagged image"
    build = next(iter(python_services(services).values()))["build"]
    context = (DEPLOY / build["context"]).resolve()
    assert context == ROOT, "the build context must be the repository root (the Dockerfile copies the monorepo)"
    dockerfile = context / build.get("dockerfile", "Dockerfile")
    assert dockerfile.is_file(), f"{dockerfile} does not exist"

    lines = dockerfile_lines(dockerfile)
    froms = [ln.split()[1] for ln in lines if ln.upper().startswith("FROM ")]
    assert froms and all(":" in f and not f.endswith(":latest") for f in froms), froms
    assert froms[-1].startswith("python:3.11"), froms
    users = [ln.split()[1] for ln in lines if ln.upper().startswith("USER ")]
    assert users and users[-1] not in ("root", "0"), "the image must run as a non-root user"

    ignored = set()
    ignore_file = dockerfile.with_name(dockerfile.name + ".dockerignore")
    if ignore_file.exists():
        ignored = {ln for ln in dockerfile_lines(ignore_file)}
    for ln in lines:
        if ln.upper().startswith("COPY ") and "--from" not in ln:
            for src in ln.split()[1:-1]:
                assert (context / src).exists(), f"COPY source {src} does not exist"
                assert src.split("/")[0] not in ignored, f"COPY source {src} is excluded by {ignore_file.name}"

    install = next(ln for ln in lines if "pip install" in ln)
    assert "-c requirements/constraints.txt" in install, "installs must be pinned by the constraints file"
    parts = [tok for tok in install.split() if tok.startswith("./")]
    for part in parts:
        assert (context / part / "pyproject.toml").is_file(), f"{part} is not an installable part"
    for name, svc in python_services(services).items():
        module = module_of(command_of(svc))
        assert any((context / p / "src" / module).is_dir() for p in parts), (
            f"{name}: module {module} is not in any part the Dockerfile installs ({parts})"
        )


def test_published_ports_are_unique_and_match_the_services(services: dict[str, dict[str, Any]]) -> None:
    seen: dict[int, str] = {}  # by host port whatever the interface: 0.0.0.0 and 127.0.0.1 clash too
    for name, svc in services.items():
        for p in published_ports(svc):
            assert p.published not in seen, f"port {p.published} published by both {seen[p.published]} and {name}"
            seen[p.published] = name
    published = {name: {p.target for p in published_ports(svc)} for name, svc in services.items()}
    assert published["detector"] == {8080} and published["mitm-proxy"] == {8082}
    assert published["prometheus"] == {9090} and published["grafana"] == {3000}
    for name in ("detector", "mitm-proxy"):
        api = flag_values(command_of(services[name]), "--api-port")
        assert [int(v) for v in api] == sorted(published[name]), f"{name}: --api-port is not the published port"


def test_images_are_pinned(services: dict[str, dict[str, Any]]) -> None:
    for name, svc in services.items():
        image = svc.get("image")
        assert image, f"{name}: no image"
        _, sep, tag = image.rpartition(":")
        assert sep and "/" not in tag, f"{name}: image {image} has no tag"
        assert tag != "latest" and re.fullmatch(r"v?\d+\.\d+\.\d+", tag), f"{name}: {image} is not a version tag"


def test_zenohd_image_is_the_version_of_the_python_binding(services: dict[str, dict[str, Any]]) -> None:
    repo, _, tag = services["zenohd"]["image"].rpartition(":")
    assert repo == "eclipse/zenoh"
    assert tag == importlib.metadata.version("eclipse-zenoh")


def test_every_python_service_is_a_client_of_zenohd(services: dict[str, dict[str, Any]]) -> None:
    for name, svc in python_services(services).items():
        cmd = command_of(svc)
        assert flag_values(cmd, "--connect") == [ZENOHD_ENDPOINT], name
        assert flag_values(cmd, "--zenoh-mode") == ["client"], name
        assert not flag_values(cmd, "--listen"), f"{name}: clients do not listen"


def test_healthchecks_probe_the_right_ports(services: dict[str, dict[str, Any]]) -> None:
    rest_port = int(str(zenohd_config().get_json("plugins/rest/http_port")).strip('"').rsplit(":", 1)[-1])
    for name, svc in services.items():
        urls = healthcheck_urls(svc)
        assert len(urls) == 1, f"{name}: expected one probed URL, got {urls}"
        port = url_port(urls[0])
        if name in python_services(services):
            assert port == metrics_port(command_of(svc)), f"{name}: healthcheck probes the wrong port"
            path = urls[0].split(str(port), 1)[1]
            assert path in ("/healthz", "/readyz", "/metrics"), f"{name}: probes {path}"
        elif name == "zenohd":
            assert port == rest_port, "zenohd: healthcheck does not probe the REST plugin's port"
        else:
            assert port in {p.target for p in published_ports(svc)}, f"{name}: probes an unpublished port"


def settings_class(package: str) -> type[Any]:
    from tod_common.settings import ServiceSettings

    mod = importlib.import_module(f"{package}.settings")
    found = [
        obj
        for obj in vars(mod).values()
        if inspect.isclass(obj)
        and issubclass(obj, ServiceSettings)
        and obj is not ServiceSettings
        and obj.__module__ == mod.__name__
    ]
    assert len(found) == 1, f"{package}.settings: expected one ServiceSettings subclass, found {found}"
    return found[0]


@pytest.mark.parametrize("name", ["vehicle-sim", "operator-sim", "mitm-proxy", "detector"])
def test_service_command_parses_with_the_real_cli(
    name: str, services: dict[str, dict[str, Any]], monkeypatch: pytest.MonkeyPatch
) -> None:
    """The flags in compose are accepted by the service's own CLI (pydantic-settings) and settings validation."""
    for var in [v for v in os.environ if v.startswith("TOD_")]:
        monkeypatch.delenv(var)
    cmd = command_of(services[name])
    package = module_of(cmd)
    assert importlib.util.find_spec(f"{package}.__main__") is not None, (
        f"{name}: `python -m {package}` has no __main__ module yet"
    )
    main = importlib.import_module(f"{package}.__main__")
    try:
        settings = main.parse_settings(cmd[3:])
    except SystemExit as exc:  # the parser rejected a flag
        pytest.fail(f"{name}: `{' '.join(cmd)}` is rejected by its CLI (exit {exc.code})")
    assert isinstance(settings, settings_class(package))
    assert settings.zenoh_mode == "client"
    assert settings.zenoh_connect == [ZENOHD_ENDPOINT]
    if "metrics_port" in type(settings).model_fields and flag_values(cmd, "--metrics-port"):
        assert settings.metrics_port == metrics_port(cmd)
        assert settings.metrics_addr == "0.0.0.0", f"{name}: /metrics must listen beyond loopback"
    else:
        assert settings.api_port == metrics_port(cmd)
        assert settings.api_host == "0.0.0.0", f"{name}: the REST API must listen beyond loopback"


def zenohd_config() -> Any:
    return zenoh.Config.from_file(str(ZENOHD_CONFIG))


def test_zenohd_config_is_a_valid_router_config(services: dict[str, dict[str, Any]]) -> None:
    """Parsed by the Zenoh binding of the image's version, which rejects unknown keys."""
    conf = zenohd_config()
    assert json.loads(conf.get_json("mode")) == "router"
    listen = json.loads(conf.get_json("listen/endpoints"))
    assert listen == ["tls/[::]:7447"]  # TLS only: nothing listens in clear
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("plugins_loading/enabled")) is True
    assert json.loads(conf.get_json("plugins/rest/__required__")) is True
    assert int(ZENOHD_ENDPOINT.rsplit(":", 1)[1]) == int(listen[0].rsplit(":", 1)[1])

    zsvc = services["zenohd"]
    cfg_path = flag_values(command_of(zsvc), "--config")
    assert len(cfg_path) == 1, "zenohd must be started with --config <mounted file>"
    assert mount_source_for(zsvc, cfg_path[0]) == ZENOHD_CONFIG.resolve()


def test_zenohd_config_check_rejects_unknown_keys(tmp_path: Path) -> None:
    bad = tmp_path / "zenohd.json5"
    bad.write_text(ZENOHD_CONFIG.read_text(encoding="utf-8").replace("scouting:", "scoutnig:", 1))
    with pytest.raises(zenoh.ZError):
        zenoh.Config.from_file(str(bad))


# ---------------------------------------------------------------------------------------------
# (3) Prometheus
# ---------------------------------------------------------------------------------------------


def check_prometheus_structure(services: dict[str, dict[str, Any]]) -> dict[str, list[str]]:
    """Jobs named after compose services, targets ``service:metrics-port``; returns job -> targets."""
    prom = load_yaml(PROMETHEUS_FILE)
    assert isinstance(prom, dict)
    configs = prom.get("scrape_configs")
    assert isinstance(configs, list) and configs, "no scrape_configs"
    jobs: dict[str, list[str]] = {}
    for sc in configs:
        job = sc.get("job_name")
        assert isinstance(job, str) and job, f"scrape config without job_name: {sc}"
        assert job not in jobs, f"duplicate job {job}"
        assert sc.get("metrics_path", "/metrics") == "/metrics", job
        targets = [t for st in sc.get("static_configs", []) for t in st.get("targets", [])]
        assert targets, f"job {job} has no targets"
        for t in targets:
            host, sep, port = str(t).rpartition(":")
            assert sep and port.isdigit(), f"target {t} is not host:port"
            if job == "prometheus":
                assert host == "localhost" and int(port) == 9090
            else:
                assert host == job, f"job {job} scrapes {host}: name jobs after the compose service"
                assert host in services, f"target {t} is not a compose service"
                assert int(port) == metrics_port(command_of(services[host])), (
                    f"{t}: {host} serves /metrics on {metrics_port(command_of(services[host]))}"
                )
        jobs[job] = targets
    missing = set(python_services(services)) - set(jobs)
    assert not missing, f"services not scraped: {missing}"

    psvc = services["prometheus"]
    cfg = [a.split("=", 1)[1] for a in command_of(psvc) if a.startswith("--config.file=")]
    assert len(cfg) == 1 and mount_source_for(psvc, cfg[0]) == PROMETHEUS_FILE.resolve()
    return jobs


def test_prometheus_scrapes_every_service(services: dict[str, dict[str, Any]]) -> None:
    check_prometheus_structure(services)


def promtool_bin() -> str:
    """promtool (Debian package `prometheus`, installed by `make browser-prometheus`); required."""
    found = shutil.which("promtool")
    if found is None:
        pytest.fail("promtool is not installed: run `make browser-prometheus` (it installs the Debian package "
                    "`prometheus`, which ships prometheus and promtool)")
    return found


def test_prometheus_config_passes_promtool() -> None:
    """``promtool check config``: the configuration and the rule files it loads (rules.yml)."""
    res = subprocess.run(
        [promtool_bin(), "check", "config", str(PROMETHEUS_FILE)], capture_output=True, text=True, timeout=60,
        check=False,
    )
    assert res.returncode == 0, res.stdout + res.stderr
    assert "rules.yml" in res.stdout + res.stderr, "promtool did not check the rule files"


# ---------------------------------------------------------------------------------------------
# Grafana provisioning
# ---------------------------------------------------------------------------------------------


def test_grafana_provisioning(services: dict[str, dict[str, Any]]) -> None:
    gsvc = services["grafana"]
    assert mount_source_for(gsvc, "/etc/grafana/provisioning/datasources/prometheus.yml") == DATASOURCES_FILE
    assert mount_source_for(gsvc, "/etc/grafana/provisioning/dashboards/dashboards.yml") == PROVIDERS_FILE

    ds = load_yaml(DATASOURCES_FILE)
    assert ds["apiVersion"] == 1 and len(ds["datasources"]) == 1
    source = ds["datasources"][0]
    assert source["type"] == "prometheus" and source["uid"] and source.get("isDefault") is True
    m = re.fullmatch(r"http://([\w-]+):(\d+)", source["url"])
    assert m and m.group(1) in services and m.group(1) == "prometheus" and int(m.group(2)) == 9090

    prov = load_yaml(PROVIDERS_FILE)
    assert prov["apiVersion"] == 1 and len(prov["providers"]) == 1
    provider = prov["providers"][0]
    assert provider["type"] == "file"
    dash_dir = mount_source_for(gsvc, provider["options"]["path"])
    assert dash_dir == DASHBOARD_FILE.parent.resolve()
    assert DASHBOARD_FILE.exists()
    home = gsvc.get("environment", {}).get("GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH")
    if home:
        assert mount_source_for(gsvc, home) == DASHBOARD_FILE.resolve()


# ---------------------------------------------------------------------------------------------
# (4) the dashboard names only metrics the services export
# ---------------------------------------------------------------------------------------------

METRIC_CLASSES = {"Counter", "Gauge", "Histogram", "Summary", "Info", "Enum"}


@dataclass(frozen=True)
class MetricDef:
    name: str  # as passed to the constructor
    kind: str  # Counter, Gauge, ...
    labels: tuple[str, ...] | None  # None: not a literal in the source
    source: Path

    @property
    def service(self) -> str:
        rel = self.source.relative_to(ROOT).parts
        return rel[1] if rel[0] == "services" else rel[0] + "/" + rel[1]


def exposed_names(name: str, kind: str) -> set[str]:
    """Sample names prometheus_client exposes for a metric family."""
    kind = kind.lower()
    if kind == "counter":
        base = name.removesuffix("_total")
        return {base + "_total", base + "_created"}
    if kind == "histogram":
        return {name + s for s in ("_bucket", "_count", "_sum", "_created")}
    if kind == "summary":
        return {name, name + "_count", name + "_sum", name + "_created"}
    if kind == "info":
        return {name.removesuffix("_info") + "_info"}
    return {name}


def _str(node: ast.AST | None) -> str | None:
    return node.value if isinstance(node, ast.Constant) and isinstance(node.value, str) else None


def _strs(node: ast.AST | None) -> tuple[str, ...] | None:
    if isinstance(node, (ast.List, ast.Tuple)) and all(_str(e) is not None for e in node.elts):
        return tuple(_str(e) or "" for e in node.elts)
    return None


def _callee(call: ast.Call) -> str | None:
    f = call.func
    return f.id if isinstance(f, ast.Name) else f.attr if isinstance(f, ast.Attribute) else None


def _arg(call: ast.Call, index: int, keyword: str) -> ast.AST | None:
    for kw in call.keywords:
        if kw.arg == keyword:
            return kw.value
    return call.args[index] if index < len(call.args) else None


def _metric_call(call: ast.Call) -> tuple[ast.AST | None, str, tuple[str, ...] | None] | None:
    kind = _callee(call)
    if kind not in METRIC_CLASSES:
        return None
    name_node = _arg(call, 0, "name")
    labels = _strs(_arg(call, 2, "labelnames"))
    if labels is None and _arg(call, 2, "labelnames") is None:
        labels = ()
    prefix = [p for p in (_str(_arg(call, 99, "namespace")), _str(_arg(call, 99, "subsystem"))) if p]
    if prefix and _str(name_node) is not None:
        name_node = ast.Constant("_".join([*prefix, _str(name_node) or ""]))
    return name_node, kind, labels


def source_files() -> Iterator[Path]:
    for top in ("services", "libs"):
        for path in sorted((ROOT / top).glob("*/src/**/*.py")):
            if ".egg-info" not in str(path) and "__pycache__" not in path.parts:
                yield path


def scan_metric_definitions() -> list[MetricDef]:
    """Every metric constructed in the services' and libs' source, read from the AST.

    Direct ``Counter("name", ...)`` calls, and calls of wrappers that pass one of their own
    parameters as the metric name (e.g. ``RejectCounter(registry, "x_rejected_messages_total", log)``).
    """
    trees = {path: ast.parse(path.read_text(encoding="utf-8"), str(path)) for path in source_files()}
    wrappers: dict[str, tuple[int, str, str, tuple[str, ...] | None]] = {}
    for tree in trees.values():
        for owner in ast.walk(tree):
            funcs: list[tuple[str, ast.FunctionDef]] = []
            if isinstance(owner, ast.ClassDef):
                funcs = [(owner.name, f) for f in owner.body if isinstance(f, ast.FunctionDef) and f.name == "__init__"]
            elif isinstance(owner, ast.FunctionDef) and owner.name != "__init__":
                funcs = [(owner.name, owner)]
            for wname, func in funcs:
                params = [a.arg for a in func.args.args]
                if params and params[0] in ("self", "cls"):
                    params = params[1:]
                for call in (n for n in ast.walk(func) if isinstance(n, ast.Call)):
                    mc = _metric_call(call)
                    if mc and isinstance(mc[0], ast.Name) and mc[0].id in params:
                        wrappers[wname] = (params.index(mc[0].id), mc[0].id, mc[1], mc[2])
    defs = []
    for path, tree in trees.items():
        # direct constructor calls count only where prometheus_client is used (not collections.Counter)
        uses_client = "prometheus_client" in path.read_text(encoding="utf-8")
        for call in (n for n in ast.walk(tree) if isinstance(n, ast.Call)):
            mc = _metric_call(call)
            if mc and uses_client and _str(mc[0]):
                defs.append(MetricDef(_str(mc[0]) or "", mc[1], mc[2], path))
            wrapper = wrappers.get(_callee(call) or "")
            if wrapper:
                index, keyword, kind, labels = wrapper
                name = _str(_arg(call, index, keyword))
                if name:
                    defs.append(MetricDef(name, kind, labels, path))
    return defs


@dataclass
class Exported:
    names: dict[str, MetricDef]  # exposed sample name -> definition

    def labels(self, sample: str) -> set[str] | None:
        d = self.names.get(sample)
        if d is None or d.labels is None:
            return None
        return set(d.labels) | ({"le"} if sample.endswith("_bucket") and d.kind == "Histogram" else set())


def runtime_metric_definitions() -> list[MetricDef]:
    """Metrics whose names the shared libs build at run time from what a service passes them
    (``<prefix>_auth_*`` of tod_common.secoc.AuthGate, ``tod_<service>_http_auth_*`` of
    tod_common.tokens.WriteAuth): the real classes, instantiated with the names the services' code passes."""
    from tod_common import secoc, tokens
    from tod_common.badinput import RejectCounter

    sources = "\n".join(p.read_text(encoding="utf-8") for p in sorted(ROOT.glob("services/*/src/**/*.py")))
    prefixes = set(re.findall(r'AuthGate\([^)]*?"(tod_[a-z_]+)"', sources))
    names = set(re.findall(r'WriteAuth(?:\.from_env)?\(\s*"([a-z_]+)"', sources))
    assert {"tod_detector", "tod_vehicle_sim", "tod_operator_sim"} <= prefixes, prefixes
    assert {"detector", "mitm"} <= names, names
    log = logging.getLogger("tests.deploy.runtime_metrics")
    out = []
    for module, build in [
        *[(secoc, lambda r, p=p: secoc.AuthGate(secoc.AUTH_OFF, r, p, RejectCounter(CollectorRegistry(), "x", log),
                                                 ["telemetry"], max_streams=1)) for p in sorted(prefixes)],
        *[(tokens, lambda r, n=n: tokens.WriteAuth(n, tokens.token_config(n, {}), r, log).failures.reject("missing"))
          for n in sorted(names)],  # a refused write: the failure counter gets a child, so its labels show
    ]:
        registry = CollectorRegistry()
        build(registry)
        for family in registry.collect():
            labels = sorted({lab for smp in family.samples for lab in smp.labels} - {"le"})
            out.append(MetricDef(family.name, family.type, tuple(labels), Path(module.__file__ or "").resolve()))
    return out


def exported_metrics() -> Exported:
    names: dict[str, MetricDef] = {}
    for d in [*scan_metric_definitions(), *runtime_metric_definitions()]:
        for sample in exposed_names(d.name, d.kind):
            names[sample] = d
    return Exported(names)


class _Stub:
    """Stand-in for collaborators a metrics class only calls lazily (e.g. gauge callbacks)."""

    def __getattr__(self, _name: str) -> Any:
        return lambda *args, **kwargs: 0

    def __call__(self, *args: Any, **kwargs: Any) -> Any:  # a callable collaborator (a gauge's value function)
        return 0

    def __iter__(self) -> Iterator[Any]:  # a collection of label values to pre-create (none)
        return iter(())


def real_registries() -> Iterator[tuple[str, CollectorRegistry]]:
    """Instantiate every ``*Metrics`` class of the service packages into its own registry."""
    for src in sorted((ROOT / "services").glob("*/src")):
        for pkg_dir in sorted(p for p in src.iterdir() if (p / "__init__.py").exists()):
            pkg = importlib.import_module(pkg_dir.name)
            for info in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + "."):
                if info.name.endswith("__main__"):
                    continue
                file = pkg_dir / (info.name.split(".", 1)[1].replace(".", "/") + ".py")
                if not file.exists() or "CollectorRegistry" not in file.read_text(encoding="utf-8"):
                    continue
                mod = importlib.import_module(info.name)
                for cls in vars(mod).values():
                    if not inspect.isclass(cls) or cls.__module__ != mod.__name__:
                        continue
                    if not cls.__name__.endswith("Metrics"):
                        continue
                    registry = CollectorRegistry()
                    kwargs: dict[str, Any] = {}
                    for p in list(inspect.signature(cls).parameters.values()):
                        if p.default is not inspect.Parameter.empty or p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD):
                            continue
                        if p.name == "registry":
                            kwargs[p.name] = registry
                        elif "log" in p.name:
                            kwargs[p.name] = logging.getLogger(f"tests.deploy.{cls.__name__}")
                        else:
                            kwargs[p.name] = _Stub()
                    cls(**kwargs)
                    yield f"{info.name}.{cls.__name__}", registry


def test_metric_scanner_agrees_with_the_real_registries() -> None:
    """The source scan finds every metric that the real metrics classes register."""
    exported = exported_metrics()
    checked = []
    for where, registry in real_registries():
        for family in registry.collect():
            real = exposed_names(family.name, family.type)
            missing = real - set(exported.names)
            assert not missing, f"{where}: the source scan misses {sorted(missing)}"
            checked.append(family.name)
    for must in ("tod_vehicle_sim_loop_lag_seconds", "tod_operator_sim_reaction_seconds", "tod_mitm_attack_active"):
        assert must in checked, f"{must} was not found in any real registry"


PROMQL_FUNCTIONS = {
    "abs",
    "absent",
    "absent_over_time",
    "avg",
    "avg_over_time",
    "bottomk",
    "ceil",
    "changes",
    "clamp",
    "clamp_max",
    "clamp_min",
    "count",
    "count_over_time",
    "count_values",
    "delta",
    "deriv",
    "exp",
    "floor",
    "group",
    "histogram_quantile",
    "idelta",
    "increase",
    "irate",
    "label_join",
    "label_replace",
    "last_over_time",
    "ln",
    "log10",
    "log2",
    "max",
    "max_over_time",
    "min",
    "min_over_time",
    "predict_linear",
    "quantile",
    "quantile_over_time",
    "rate",
    "resets",
    "round",
    "scalar",
    "sort",
    "sort_desc",
    "sqrt",
    "stddev",
    "stddev_over_time",
    "stdvar",
    "sum",
    "sum_over_time",
    "time",
    "timestamp",
    "topk",
    "vector",
}
PROMQL_KEYWORDS = {
    "by",
    "without",
    "on",
    "ignoring",
    "group_left",
    "group_right",
    "bool",
    "and",
    "or",
    "unless",
    "offset",
    "inf",
    "nan",
}


def parse_promql(expr: str) -> tuple[set[str], set[str], set[str]]:
    """(metric names, function names, label names) of a PromQL expression (enough for dashboards)."""
    labels: set[str] = set()
    e = re.sub(r'"(?:[^"\\]|\\.)*"|\'(?:[^\'\\]|\\.)*\'', '""', expr)
    for block in re.findall(r"\{([^}]*)\}", e):
        labels |= set(re.findall(r"([a-zA-Z_]\w*)\s*(?:=~|!~|!=|=)", block))
    e = re.sub(r"\{[^}]*\}", " ", e)
    e = re.sub(r"\[[^\]]*\]", " ", e)
    e = re.sub(r"\boffset\s+\S+", " ", e)
    for clause in re.findall(r"\b(?:by|without|on|ignoring|group_left|group_right)\s*\(([^)]*)\)", e):
        labels |= {x.strip() for x in clause.split(",") if x.strip()}
    e = re.sub(r"\b(?:by|without|on|ignoring|group_left|group_right)\s*\([^)]*\)", " ", e)
    e = re.sub(r"(?<![\w:])\d+(?:\.\d+)?(?:[eE][+-]?\d+)?", " ", e)
    functions = set(re.findall(r"([a-zA-Z_]\w*)\s*\(", e)) - PROMQL_KEYWORDS  # `x or (y)` is no call
    idents = set(re.findall(r"[a-zA-Z_:][\w:]*", e))
    metrics = idents - functions - PROMQL_KEYWORDS
    return metrics, functions, labels


def test_promql_parser() -> None:
    m, f, lab = parse_promql("histogram_quantile(0.99, sum by (le) (rate(tod_x_seconds_bucket[1m])))")
    assert (m, f, lab) == ({"tod_x_seconds_bucket"}, {"histogram_quantile", "sum", "rate"}, {"le"})
    m, f, lab = parse_promql('sum by (job, reason) (rate(a_total{reason!="x"}[5m] offset 1h)) / on (job) b')
    assert m == {"a_total", "b"} and lab == {"job", "reason"} and f == {"sum", "rate"}
    assert parse_promql("up")[0] == {"up"}
    assert parse_promql("1e3 * tod_detector_vehicles")[0] == {"tod_detector_vehicles"}
    m, f, lab = parse_promql("a or (b unless b offset 5m) and on (job) (up offset 5m == 1)")
    assert (m, f, lab) == ({"a", "b", "up"}, set(), {"job"})


def load_dashboard() -> dict[str, Any]:
    doc: dict[str, Any] = json.loads(DASHBOARD_FILE.read_text(encoding="utf-8"))
    return doc


def dashboard_targets(dash: dict[str, Any] | None = None) -> Iterator[tuple[str, dict[str, Any]]]:
    def walk(panels: list[dict[str, Any]]) -> Iterator[dict[str, Any]]:
        for p in panels:
            yield p
            yield from walk(p.get("panels", []))

    for panel in walk((dash or load_dashboard())["panels"]):
        for target in panel.get("targets", []):
            yield panel["title"], target


def test_dashboard_is_well_formed() -> None:
    dash = json.loads(DASHBOARD_FILE.read_text(encoding="utf-8"))
    assert dash["uid"] and dash["title"] and isinstance(dash["schemaVersion"], int)
    uid = load_yaml(DATASOURCES_FILE)["datasources"][0]["uid"]
    ids = [p["id"] for p in dash["panels"]]
    assert len(ids) == len(set(ids)), "panel ids must be unique"
    cells: dict[tuple[int, int], str] = {}
    for p in dash["panels"]:
        g = p["gridPos"]
        assert g["x"] >= 0 and g["x"] + g["w"] <= 24, f"{p['title']}: wider than the grid"
        for x in range(g["x"], g["x"] + g["w"]):
            for y in range(g["y"], g["y"] + g["h"]):
                assert (x, y) not in cells, f"{p['title']} overlaps {cells[(x, y)]}"
                cells[(x, y)] = p["title"]
        if p["type"] == "row":
            continue
        assert p["datasource"]["uid"] == uid, f"{p['title']}: not the provisioned datasource"
        assert p.get("targets"), f"{p['title']}: no queries"
        refs = [t["refId"] for t in p["targets"]]
        assert len(refs) == len(set(refs)), f"{p['title']}: duplicate refId"
        for t in p["targets"]:
            assert t.get("expr", "").strip(), f"{p['title']}: empty query"
            assert t.get("datasource", {"uid": uid})["uid"] == uid


def dashboard_problems(dash: dict[str, Any], exported: Exported) -> list[str]:
    """Metrics no service exports, unknown functions, labels the metrics do not carry."""
    problems: list[str] = []
    for title, target in dashboard_targets(dash):
        metrics, functions, labels = parse_promql(target["expr"])
        if not metrics:
            problems.append(f"{title}: {target['expr']!r} names no metric")
        problems += [
            f"{title}: metric {name} is exported by no service"
            for name in sorted(metrics - set(exported.names) - PROMETHEUS_SERIES)
        ]
        problems += [f"{title}: unknown PromQL function {f}()" for f in sorted(functions - PROMQL_FUNCTIONS)]
        label_sets = [exported.labels(n) for n in sorted(metrics & set(exported.names))]
        if label_sets and all(ls is not None for ls in label_sets):  # skip when a label list is not literal
            available = set(TARGET_LABELS).union(*[ls for ls in label_sets if ls is not None])
            problems += [
                f"{title}: {target['expr']} uses label {lab}, which its metrics do not have"
                for lab in sorted(labels - available)
            ]
    return problems


def test_dashboard_queries_only_exported_metrics() -> None:
    problems = dashboard_problems(load_dashboard(), exported_metrics())
    assert not problems, "\n".join(problems)


def test_dashboard_check_catches_unexported_metrics_and_labels() -> None:
    """The check above can fail: a doctored copy of the dashboard is caught on each count."""
    dash = load_dashboard()
    panel = next(p for p in dash["panels"] if p.get("targets"))
    panel["targets"] = [
        {"refId": "A", "expr": "rate(tod_detector_no_such_metric_total[1m])"},
        {"refId": "B", "expr": "sum by (vehicle_id) (rate(tod_mitm_commands_total[1m]))"},
        {"refId": "C", "expr": "frobnicate(tod_detector_vehicles)"},
    ]
    problems = "\n".join(dashboard_problems(dash, exported_metrics()))
    assert "tod_detector_no_such_metric_total is exported by no service" in problems
    assert "uses label vehicle_id" in problems
    assert "unknown PromQL function frobnicate()" in problems


def test_dashboard_metrics_come_from_scraped_services(services: dict[str, dict[str, Any]]) -> None:
    exported = exported_metrics()
    jobs = check_prometheus_structure(services)
    for title, target in dashboard_targets():
        for name in parse_promql(target["expr"])[0] & set(exported.names):
            svc = exported.names[name].service
            if svc.startswith("libs/"):
                continue
            assert svc in jobs, f"{title}: {name} comes from {svc}, which Prometheus does not scrape"


def test_dashboard_covers_every_service() -> None:
    exported = exported_metrics()
    covered = {
        exported.names[n].service
        for _, t in dashboard_targets()
        for n in parse_promql(t["expr"])[0]
        if n in exported.names
    }
    assert {"vehicle-sim", "operator-sim", "mitm-proxy"} <= covered, covered
    assert any(n.startswith("tod_detector_") for _, t in dashboard_targets() for n in parse_promql(t["expr"])[0]), (
        "no detector panel"
    )


# ---------------------------------------------------------------------------------------------
# (5) security wiring: mutual TLS, access control, secrets, tokens, Grafana's password
# ---------------------------------------------------------------------------------------------

#: compose service -> the role (certificate common name) its Zenoh client certificate must carry
SERVICE_ROLES = {"detector": "detector", "mitm-proxy": "mitm", "vehicle-sim": "vehicle", "operator-sim": "operator"}
TOKEN_VARS = {"detector": "TOD_DETECTOR_TOKEN_FILE", "mitm-proxy": "TOD_MITM_TOKEN_FILE"}
SECRETS_DIR = "/run/secrets/"


def secret_targets(svc: dict[str, Any]) -> dict[str, str]:
    """container path -> secret name of a service's ``secrets:`` (long or short syntax)."""
    out = {}
    for entry in svc.get("secrets", []):
        source = entry["source"] if isinstance(entry, dict) else str(entry)
        target = entry.get("target", source) if isinstance(entry, dict) else source
        out[target if target.startswith("/") else SECRETS_DIR + target] = source
    return out


def secret_file(compose: dict[str, Any], name: str) -> str:
    spec = compose.get("secrets", {}).get(name)
    assert isinstance(spec, dict) and isinstance(spec.get("file"), str), f"secret {name} is not a file secret"
    return str(spec["file"])


def test_secrets_are_declared_used_and_under_the_ignored_secrets_dir(compose: dict[str, Any]) -> None:
    declared = set(compose.get("secrets", {}))
    used = {name for svc in compose["services"].values() for name in secret_targets(svc).values()}
    assert used == declared, f"undeclared: {used - declared}, unused: {declared - used}"
    for name in declared:
        assert secret_file(compose, name).startswith("./secrets/"), name
    ignore = (DEPLOY / ".gitignore").read_text(encoding="utf-8").split()
    assert "secrets/" in ignore, "deploy/secrets/ must be git-ignored"


def test_secret_files_are_the_ones_the_tools_write(compose: dict[str, Any], tmp_path: Path) -> None:
    """`make certs` (tod certs generate --tokens) and `tod keys generate` write every file compose mounts."""
    from tod_cli.certs import certs_main

    assert certs_main(["generate", "--out", str(tmp_path), "--tokens", "--days", "1"]) == 0
    written = {p.name for p in tmp_path.iterdir()} | {"tod-keys.json"}  # + `tod keys generate --out ...`
    wanted = {Path(secret_file(compose, n)).name for n in compose["secrets"]}
    assert wanted <= written, f"compose mounts files no tool writes: {sorted(wanted - written)}"
    makefile = (ROOT / "Makefile").read_text(encoding="utf-8")
    assert re.search(r"^certs:.*\n\t.*tod certs generate --out \$\(CERTS_DIR\) --tokens", makefile, re.M)
    assert re.search(r"^CERTS_DIR \?= deploy/secrets$", makefile, re.M)


def test_every_python_service_speaks_mutual_tls_with_its_own_role_certificate(compose: dict[str, Any]) -> None:
    for name, role in SERVICE_ROLES.items():
        svc = compose["services"][name]
        env, mounted = svc.get("environment", {}), secret_targets(svc)
        assert flag_values(command_of(svc), "--connect") == [ZENOHD_ENDPOINT], name
        files = {}
        for var in ("TOD_ZENOH_TLS_CA", "TOD_ZENOH_TLS_CERT", "TOD_ZENOH_TLS_KEY"):
            path = env.get(var)
            assert path in mounted, f"{name}: {var}={path} is not a mounted secret"
            files[var] = secret_file(compose, mounted[path])
        assert files["TOD_ZENOH_TLS_CA"] == "./secrets/ca.crt", name
        assert files["TOD_ZENOH_TLS_CERT"] == f"./secrets/{role}.crt", f"{name} must present the {role} certificate"
        assert files["TOD_ZENOH_TLS_KEY"] == f"./secrets/{role}.key", name
        others = {secret_file(compose, s) for s in mounted.values()} - {f"./secrets/{role}.key"}
        assert not any(f.endswith(".key") for f in others), f"{name} gets another identity's private key: {others}"


def test_every_python_service_reads_the_secoc_key_file(compose: dict[str, Any]) -> None:
    for name in SERVICE_ROLES:
        svc = compose["services"][name]
        assert svc["environment"].get("TOD_KEYS_FILE") == "/run/secrets/tod-keys.json", name
        assert secret_file(compose, secret_targets(svc)["/run/secrets/tod-keys.json"]) == "./secrets/tod-keys.json"


def test_rest_tokens_come_from_secret_files_never_inline(compose: dict[str, Any], tmp_path: Path) -> None:
    from tod_common.tokens import token_config

    for name, svc in compose["services"].items():
        env = {str(k): str(v) for k, v in (svc.get("environment") or {}).items()}
        inline = [k for k in env if k.endswith("_TOKEN") or k.endswith("_INSECURE_NO_TOKEN")]
        assert not inline, f"{name}: {inline} (tokens belong in secret files; no insecure opt-out in compose)"
    for name, var in TOKEN_VARS.items():
        svc = compose["services"][name]
        path = svc["environment"].get(var)
        mounted = secret_targets(svc)
        assert path in mounted, f"{name}: {var}={path} is not a mounted secret"
        assert secret_file(compose, mounted[path]) == f"./secrets/{Path(path).name}"
    # the variables are the ones the apps read: a secret file named by them configures the app's token
    for service, var in (("detector", TOKEN_VARS["detector"]), ("mitm", TOKEN_VARS["mitm-proxy"])):
        secret = tmp_path / f"{service}-token"
        secret.write_text("s3cret-token-of-the-stack-0123456789\n")
        assert token_config(service, {var: str(secret)}).token == b"s3cret-token-of-the-stack-0123456789"


def test_zenohd_speaks_mutual_tls_only_with_its_mounted_certificates(compose: dict[str, Any]) -> None:
    conf = zenohd_config()
    tls = json.loads(conf.get_json("transport/link/tls"))
    assert tls["enable_mtls"] is True
    listen = json.loads(conf.get_json("listen/endpoints"))
    assert listen and all(e.startswith("tls/") for e in listen), listen
    mounted = secret_targets(compose["services"]["zenohd"])
    for key, file in (("root_ca_certificate", "ca.crt"), ("listen_certificate", "router.crt"),
                      ("listen_private_key", "router.key")):
        assert tls[key] in mounted, f"zenohd: {key}={tls[key]} is not a mounted secret"
        assert secret_file(compose, mounted[tls[key]]) == f"./secrets/{file}"


def test_zenohd_access_control_is_the_codes(compose: dict[str, Any]) -> None:
    """deploy/zenoh/zenohd.json5's access_control equals tod_common.zenoh_acl.acl_config() (regenerate it with
    `python -m tod_common.zenoh_acl`), default deny, and grants every role a compose service runs as."""
    from tod_common.zenoh_io import acl_config, make_config

    shipped = json.loads(zenohd_config().get_json("access_control"))
    code = json.loads(make_config("router", acl=acl_config()).get_json("access_control"))
    assert shipped == code, "zenohd.json5's access_control differs from acl_config(): python -m tod_common.zenoh_acl"
    assert shipped["enabled"] is True and shipped["default_permission"] == "deny"
    names = {cn for subj in shipped["subjects"] for cn in subj["cert_common_names"] or ()}
    assert set(SERVICE_ROLES.values()) <= names
    assert all(r["permission"] == "allow" for r in shipped["rules"])  # deny is the default, never a rule


def test_grafana_admin_password_comes_from_the_environment(compose: dict[str, Any]) -> None:
    env = compose["services"]["grafana"]["environment"]
    value = str(env.get("GF_SECURITY_ADMIN_PASSWORD", ""))
    assert re.fullmatch(r"\$\{GRAFANA_ADMIN_PASSWORD:\?[^}]+\}", value), (
        f"the admin password must come from $GRAFANA_ADMIN_PASSWORD with no default (got {value!r})"
    )
    assert "admin" not in value.split(":?", 1)[0].lower().replace("grafana_admin_password", "")
