"""deploy/prometheus/rules.yml: the stack's alerting rules, checked and unit-tested with promtool.

promtool (Debian package `prometheus`, ``make browser-prometheus``) is required: without it
these tests fail and say how to install it. ``promtool check rules`` validates the rules,
``promtool test rules`` runs deploy/prometheus/rules.test.yml, and the checks below make sure
that file tests every alert both firing and not firing, that the unit tests fail when the
rules lose what they are there for, and that the rules name only metrics (and labels) the
services export and only jobs Prometheus scrapes. tests/e2e/test_prometheus_real.py then
evaluates the same rules in a real Prometheus scraping a running demo.
"""

from __future__ import annotations

import importlib.util
import re
import shutil
import subprocess
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import yaml

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
PROMETHEUS_DIR = ROOT / "deploy" / "prometheus"
RULES_FILE = PROMETHEUS_DIR / "rules.yml"
RULES_TEST_FILE = PROMETHEUS_DIR / "rules.test.yml"
PROMETHEUS_FILE = PROMETHEUS_DIR / "prometheus.yml"
SEVERITIES = {"critical", "warning", "info"}


def _compose_checks() -> ModuleType:
    """The helpers of test_deploy_compose.py (promtool, the PromQL parser, the exported-metric scan, compose)."""
    name = "pcads_deploy_compose_checks"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, HERE / "test_deploy_compose.py")
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module  # dataclasses look their module up while the class is built
        spec.loader.exec_module(module)
    return sys.modules[name]


checks = _compose_checks()


def load_yaml(path: Path) -> Any:
    with path.open(encoding="utf-8") as f:
        return yaml.safe_load(f)


def alert_rules(doc: dict[str, Any] | None = None) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for group in (doc or load_yaml(RULES_FILE))["groups"]:
        for rule in group["rules"]:
            assert "alert" in rule, f"{group['name']}: only alerting rules here, got {rule}"
            assert rule["alert"] not in out, f"alert {rule['alert']} defined twice"
            out[rule["alert"]] = rule
    return out


def run_promtool(*args: str, cwd: Path = PROMETHEUS_DIR) -> subprocess.CompletedProcess[str]:
    return subprocess.run([checks.promtool_bin(), *args], capture_output=True, text=True, timeout=120, check=False,
                          cwd=cwd)


# ---------------------------------------------------------------------------------------------
# promtool
# ---------------------------------------------------------------------------------------------


def test_rules_pass_promtool_check() -> None:
    res = run_promtool("check", "rules", str(RULES_FILE))
    assert res.returncode == 0, res.stdout + res.stderr
    assert f"SUCCESS: {len(alert_rules())} rules found" in res.stdout, res.stdout


def test_rules_unit_tests_pass() -> None:
    res = run_promtool("test", "rules", RULES_TEST_FILE.name)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "SUCCESS" in res.stdout, res.stdout


def test_every_alert_is_tested_firing_and_not_firing() -> None:
    doc = load_yaml(RULES_TEST_FILE)
    assert doc["rule_files"] == [RULES_FILE.name]
    fires: set[str] = set()
    quiet: set[str] = set()
    for case in doc["tests"]:
        for t in case.get("alert_rule_test", []):
            (fires if t.get("exp_alerts") else quiet).add(t["alertname"])
            for alert in t.get("exp_alerts") or []:
                assert alert.get("exp_annotations"), f"{case['name']}: {t['alertname']} without its annotations"
    alerts = set(alert_rules())
    assert not (fires | quiet) - alerts, f"tests of alerts rules.yml does not define: {(fires | quiet) - alerts}"
    assert not alerts - fires, f"never tested firing: {sorted(alerts - fires)}"
    assert not alerts - quiet, f"never tested not firing: {sorted(alerts - quiet)}"


def _mutated_rules_fail(tmp_path: Path, mutate: Any, must_name: str) -> None:
    text = RULES_FILE.read_text(encoding="utf-8")
    mutated = mutate(text)
    assert mutated != text, "the mutation changed nothing"
    (tmp_path / RULES_FILE.name).write_text(mutated, encoding="utf-8")
    shutil.copy(RULES_TEST_FILE, tmp_path / RULES_TEST_FILE.name)
    assert run_promtool("check", "rules", RULES_FILE.name, cwd=tmp_path).returncode == 0, "mutant is not valid"
    res = run_promtool("test", "rules", RULES_TEST_FILE.name, cwd=tmp_path)
    assert res.returncode != 0, "the unit tests pass on rules that lost their point"
    assert f"alertname: {must_name}," in res.stdout + res.stderr, res.stdout + res.stderr


NEW_SERIES = re.compile(r"\(\((tod_\w+(?:\{[^}]*\})?)\s+unless\s+tod_\w+\s+offset 5m\)\s+and on \(job, instance\) "
                        r"\(up offset 5m == 1\)\)\s+or\s+")


def test_unit_tests_catch_a_rule_that_misses_the_first_events(tmp_path: Path) -> None:
    """Without the new-series part, the first burst of a new rejection reason (or the first alert of a
    kind) is not counted, and rules.test.yml says so."""
    _mutated_rules_fail(tmp_path, lambda text: NEW_SERIES.sub("", text), "PcadsInputRejected")


def test_unit_tests_catch_a_rule_that_counts_old_totals_as_new(tmp_path: Path) -> None:
    """Without the `up offset 5m` guard, a freshly started Prometheus would alert on every old total."""
    _mutated_rules_fail(
        tmp_path, lambda text: re.sub(r"\s+and on \(job, instance\) \(up offset 5m == 1\)", "", text),
        "PcadsCriticalAlert")


# ---------------------------------------------------------------------------------------------
# what the rules name
# ---------------------------------------------------------------------------------------------


def test_every_alert_has_a_severity_and_annotations() -> None:
    for name, rule in alert_rules().items():
        assert re.fullmatch(r"Pcads[A-Z]\w+", name), name
        assert rule.get("labels", {}).get("severity") in SEVERITIES, f"{name}: severity must be one of {SEVERITIES}"
        annotations = rule.get("annotations", {})
        assert annotations.get("summary") and annotations.get("description"), f"{name}: summary and description"


def metric_catalog() -> dict[str, set[str] | None]:
    """Every metric the services export -> its labels (None: not known from the source)."""
    exported = checks.exported_metrics()
    catalog: dict[str, set[str] | None] = {name: exported.labels(name) for name in exported.names}
    catalog.update({name: set() for name in checks.PROMETHEUS_SERIES})
    return catalog


def rule_problems(rules: dict[str, dict[str, Any]], catalog: dict[str, set[str] | None]) -> list[str]:
    problems = []
    for name, rule in rules.items():
        metrics, functions, labels = checks.parse_promql(rule["expr"])
        problems += [f"{name}: metric {m} is exported by no service" for m in sorted(metrics - set(catalog))]
        problems += [f"{name}: unknown PromQL function {f}()" for f in sorted(functions - checks.PROMQL_FUNCTIONS)]
        known = [catalog[m] for m in metrics if m in catalog]
        if known and all(ls is not None for ls in known):
            available = set(checks.TARGET_LABELS).union(*[ls for ls in known if ls is not None])
            problems += [f"{name}: label {lab} is on none of its metrics" for lab in sorted(labels - available)]
    return problems


def test_rules_name_only_exported_metrics_and_their_labels() -> None:
    problems = rule_problems(alert_rules(), metric_catalog())
    assert not problems, "\n".join(problems)


def test_rule_check_catches_unknown_metrics_and_labels() -> None:
    """The check above can fail: doctored rules are caught on each count."""
    doctored = {
        "A": {"expr": "rate(tod_detector_no_such_metric_total[5m]) > 0"},
        "B": {"expr": "sum by (vehicle_id) (increase(tod_mitm_http_auth_failures_total[5m])) > 0"},
        "C": {"expr": "increase(tod_vehicle_sim_http_auth_failures_total[5m]) > 0"},  # the simulators have no REST
    }
    problems = "\n".join(rule_problems(doctored, metric_catalog()))
    assert "A: metric tod_detector_no_such_metric_total is exported by no service" in problems
    assert "B: label vehicle_id is on none of its metrics" in problems
    assert "C: metric tod_vehicle_sim_http_auth_failures_total is exported by no service" in problems


def test_job_matchers_name_scraped_jobs() -> None:
    jobs = {sc["job_name"] for sc in load_yaml(PROMETHEUS_FILE)["scrape_configs"]}
    for name, rule in alert_rules().items():
        for op, value in re.findall(r'\bjob\s*(=~|=)\s*"([^"]*)"', rule["expr"]):
            named = set(value.split("|")) if op == "=~" else {value}
            assert named <= jobs, f"{name}: job {named - jobs} is not scraped (jobs: {sorted(jobs)})"


def test_alert_kind_matchers_cover_every_kind_once() -> None:
    from tod_detector.model import AlertKind

    rules = alert_rules()

    def kinds(alert: str) -> set[str]:
        found = {m for m in re.findall(r'kind=~"([^"]+)"', rules[alert]["expr"])}
        assert len(found) == 1, f"{alert}: one kind matcher, repeated identically ({found})"
        return set(next(iter(found)).split("|"))

    critical, warning = kinds("PcadsCriticalAlert"), kinds("PcadsWarningAlert")
    assert not critical & warning, critical & warning
    every = {k.value for k in AlertKind}
    assert critical | warning == every, (
        f"unknown kinds: {(critical | warning) - every}, kinds in no rule: {every - critical - warning}")


def test_rule_files_reach_the_container() -> None:
    """prometheus.yml loads rules.yml relative to itself: beside it in the repository (promtool) and in the
    container (compose mounts both into the configuration's directory)."""
    prom = load_yaml(PROMETHEUS_FILE)
    assert prom["rule_files"] == [RULES_FILE.name]
    assert (PROMETHEUS_FILE.parent / prom["rule_files"][0]).resolve() == RULES_FILE
    psvc = load_yaml(checks.COMPOSE_FILE)["services"]["prometheus"]
    config = next(a.split("=", 1)[1] for a in checks.command_of(psvc) if a.startswith("--config.file="))
    assert checks.mount_source_for(psvc, config) == PROMETHEUS_FILE.resolve()
    in_container = str(Path(config).parent / prom["rule_files"][0])
    assert checks.mount_source_for(psvc, in_container) == RULES_FILE.resolve()
    # the unit tests stay in the repository
    assert all(m.source != "./prometheus/rules.test.yml" for m in checks.mounts(psvc))


def test_deploy_readme_lists_every_alert_with_its_severity() -> None:
    readme = (ROOT / "deploy" / "README.md").read_text(encoding="utf-8")
    rows = dict(re.findall(r"^\| `(Pcads\w+)` \| (\w+) \|", readme, re.M))
    defined = {name: rule["labels"]["severity"] for name, rule in alert_rules().items()}
    assert rows == defined, (f"deploy/README.md's table of alerts: missing {sorted(set(defined) - set(rows))}, "
                             f"unknown {sorted(set(rows) - set(defined))}, "
                             f"severity differs {sorted(n for n in rows if n in defined and rows[n] != defined[n])}")
