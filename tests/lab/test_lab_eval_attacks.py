"""tod eval --attacks / --adaptive with authentication on the simulated wire (issue 8): under an outsider the
stealth pulse is refused by the vehicle and caught by integrity.auth_failure; under an insider every message
verifies and the residual catches it; a forged context event is delivered, rejected and alerted; the adaptive
benchmark writes its targets."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from tod_lab import dataset, eval_attacks, eval_jobs, eval_replay, evaluate
from tod_lab.eval_replay import Result
from tod_lab.maneuvers import spec_from_record, spec_record
from tod_lab.simulate import AuthMode, simulate
from tod_mitm_proxy.attacks import AttackSpec, Trigger

PULSE = AttackSpec(vehicle_id="sim-1", profile="pulse", magnitude_deg=150.0, direction="oppose", duration_s=2.0,
                   trigger=Trigger(kind="turn_start"), stealth=True)
FORGE = AttackSpec(vehicle_id="sim-1", profile="context_forge", magnitude_deg=150.0, direction="oppose",
                   duration_s=2.0, trigger=Trigger(kind="turn_start"), stealth=True)


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("attackdata")
    dataset.generate(out, seed=3, counts={"lt": 0, "rt": 0, "ut": 0}, configs=["ev4"],
                     test_counts={"lt": 1, "rt": 0, "ut": 0}, attacks_per_set=1, plant="spread", soak_hours=0.0)
    return out


def _run(data_dir: Path, specs: list[AttackSpec], auth: AuthMode) -> list[Result]:
    jobs = eval_jobs.custom_jobs(dataset.load(data_dir), specs, 1, ("lt",), seed=0)
    return eval_replay.run(jobs, workers=1, progress=False, data=data_dir, auth=auth)


def _in_window(r: Result, kind: str) -> bool:
    assert r.attack_start is not None and r.attack_end is not None
    return any(r.attack_start <= t <= r.attack_end + 5.0 for t in r.kind_starts.get(kind, ()))


def test_outsider_pulse_is_refused_by_the_vehicle_and_alerted(data_dir: Path) -> None:
    results = _run(data_dir, [PULSE], "outsider")
    (atk,) = [r for r in results if r.job.kind == "custom"]
    (twin,) = [r for r in results if r.job.kind == "clean"]
    assert _in_window(atk, "integrity.auth_failure"), atk.kind_starts
    st = atk.auth_stats
    assert st.commands_tampered == 20 and st.commands_refused == 20 and st.commands_executed == 0
    assert not twin.kind_starts and twin.auth_stats.commands_tampered == 0

    # the trace itself: the vehicle executed only what the operator sent, and counted what it refused
    job = next(j for j in eval_jobs.custom_jobs(dataset.load(data_dir), [PULSE], 1, ("lt",)) if j.kind == "custom")
    assert job.spec is not None
    tr = simulate(dataclasses.replace(spec_from_record(job.spec), auth="outsider"))
    assert sum(tr.rejected) == 20 and sum(tr.attacked) == 20 and not any(tr.silent)
    by_seq = {c.header.seq: c for c in tr.sent}
    for m in tr.telemetry:
        if m.HasField("echo"):
            assert m.echo.steering_wheel_deg == by_seq[m.echo.seq].steering_wheel_deg
    assert tr.telemetry[-1].commands_rejected_auth == 20


def test_insider_pulse_verifies_and_the_residual_catches_it(data_dir: Path) -> None:
    (atk,) = [r for r in _run(data_dir, [PULSE], "insider") if r.job.kind == "custom"]
    assert _in_window(atk, "physics.residual"), atk.kind_starts
    assert "integrity.auth_failure" not in atk.kind_starts
    st = atk.auth_stats
    assert st.commands_tampered == 20 and st.commands_executed == 20 and st.commands_refused == 0
    assert st.telemetry_tampered > 0 and st.telemetry_rejected == 0  # stealth rewrites, re-signed


def test_forged_context_event_is_delivered_rejected_and_alerted(data_dir: Path) -> None:
    for auth in ("insider", "outsider"):
        (atk,) = [r for r in _run(data_dir, [FORGE], auth) if r.job.kind == "custom"]
        st = atk.auth_stats
        assert (st.forged_context, st.forged_rejected, st.forged_alerted) == (1, 1, 1), auth
        assert _in_window(atk, "integrity.auth_failure"), (auth, atk.kind_starts)
    # without keys the event reaches the core unauthenticated: kept for audit, no authentication alert
    (off,) = [r for r in _run(data_dir, [FORGE], "off") if r.job.kind == "custom"]
    assert off.auth_stats.forged_context == 1 and off.auth_stats.forged_rejected == 0
    assert "integrity.auth_failure" not in off.kind_starts
    assert _in_window(off, "physics.residual")  # the forged weather excuses nothing of the residual


def test_auth_is_recorded_only_when_not_the_default(data_dir: Path) -> None:
    spec = dataset.load(data_dir).spec("ev4", "test", 0)
    assert "auth" not in spec_record(spec)
    rec = spec_record(dataclasses.replace(spec, auth="outsider"))
    assert rec["auth"] == "outsider" and spec_from_record(rec).auth == "outsider"
    with pytest.raises(ValueError, match="auth must be one of"):
        dataclasses.replace(spec, auth="bogus")  # type: ignore[arg-type]


def test_spec_labels_tell_pedal_and_adaptive_specs_apart() -> None:
    labels = [eval_jobs.spec_label(s) for s in eval_jobs.load_specs(eval_attacks.ADAPTIVE_FILE)]
    assert len(set(labels)) == len(labels) == 7
    assert eval_jobs.spec_label(PULSE) == "pulse 150 deg oppose 2 s turn_start stealth"  # unchanged
    assert any("accelerator 40 %" in x for x in labels) and any("brake 40 %" in x for x in labels)
    assert any(x.startswith("drift 90 deg <= 30 deg/s") for x in labels)
    assert any("config unknown" in x for x in labels) and any("weather 150 m" in x for x in labels)


def test_adaptive_benchmark_writes_its_targets(data_dir: Path, tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    specs = tmp_path / "specs.json"
    specs.write_text(json.dumps([PULSE.model_dump(mode="json"), FORGE.model_dump(mode="json")]), encoding="utf-8")
    out = tmp_path / "adaptive.json"
    assert evaluate.eval_main(["--data", str(data_dir), "--adaptive", "--attacks", str(specs), "--per-attack", "1",
                               "--maneuvers", "lt", "--soak-hours", "0", "--jobs", "1", "--json", str(out)]) == 0
    rep = json.loads(out.read_text(encoding="utf-8"))
    assert set(rep["modes"]) == {"insider", "outsider"} and rep["baseline"]["auth"] == "off"
    names = [t["target"] for t in rep["targets"]]
    assert any(n.startswith("outsider: combined ADR") for n in names)
    assert any(n.startswith("forged context events rejected and alerted") for n in names)
    assert any(n.startswith("insider: clean false alarms") for n in names)
    ins = {p["profile"]: p for p in rep["modes"]["insider"]["profiles"]}
    assert ins["pulse"]["physics_ca"]["adr"] == 1.0 and ins["context_forge"]["auth"]["adr"] == 1.0
    out_ = {p["profile"]: p for p in rep["modes"]["outsider"]["profiles"]}
    assert out_["pulse"]["auth"]["adr"] == 1.0 and out_["pulse"]["auth_stats"]["commands_executed"] == 0
    block = eval_attacks.readme_block(rep, "targets")
    assert block.startswith("<!-- eval:adaptive:targets -->\n| target |") and block.endswith("<!-- /eval -->")
    readme = tmp_path / "README.md"
    readme.write_text("intro\n<!-- eval:adaptive:summary -->\nold\n<!-- /eval -->\nend\n", encoding="utf-8")
    assert eval_attacks.update_readme(readme, rep)
    text = readme.read_text(encoding="utf-8")
    assert "old" not in text and "| pulse 150 deg oppose 2 s turn_start stealth | insider |" in text
    (tmp_path / "adaptive.json").write_text(json.dumps(rep), encoding="utf-8")
    assert eval_attacks.render_readme(text, tmp_path) == text  # rendering is stable
    with pytest.raises(ValueError, match="unknown README block"):
        eval_attacks.render_blocks("<!-- eval:adaptive:nope -->\nx\n<!-- /eval -->", rep)
    assert "Issue 8 targets" in capsys.readouterr().out


def test_outsider_does_not_apply_to_the_papers_protocol(capsys: pytest.CaptureFixture[str]) -> None:
    assert evaluate.eval_main(["--protocol", "paper", "--auth", "outsider"]) == evaluate.EXIT_USAGE
    assert "outsider" in capsys.readouterr().err


def test_the_default_evaluation_is_the_same_under_insider_and_off(data_dir: Path) -> None:
    # the published figures keep their meaning: with every message verifying (insider) the paper's sets see
    # exactly the alerts of the unauthenticated wire (off)
    jobs = eval_jobs.default_jobs(dataset.load(data_dir), "ev4", soak_hours=0.0)
    runs = {auth: eval_replay.run(jobs, workers=1, progress=False, data=data_dir, auth=auth)
            for auth in ("off", "insider")}
    assert [(r.starts, r.kind_starts) for r in runs["off"]] == [(r.starts, r.kind_starts) for r in runs["insider"]]
    assert any(r.kind_starts for r in runs["insider"] if r.job.kind == "attack")
