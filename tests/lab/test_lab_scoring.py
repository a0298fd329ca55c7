"""tod eval's one detection rule (tod_lab.scoring) and the custom-attack maneuver draw: pure, fast."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any

import numpy as np
import pytest

from tod_detector.model import AlertKind, AlertStatus, NewAlert, Severity
from tod_lab import eval_jobs, eval_replay, scoring
from tod_lab.scoring import Rule, Run

RULE = Rule()


def attacked(starts: list[float], first: float = 20.0, last: float = 21.9, duration: float = 60.0) -> Run:
    return Run("attacked", tuple(starts), duration, (first, last))


# --- the window rule ----------------------------------------------------------------------------------------


def test_an_alert_60_s_after_the_attack_is_a_false_alarm_not_a_detection() -> None:
    o = scoring.score(attacked([21.9 + 60.0], duration=120.0), RULE)
    assert not o.detected and o.delay_s is None and o.false_alarms == 1
    # the window [20, 26.9] is not exposure; the rest of the run is
    assert o.exposure_s == pytest.approx(120.0 - 6.9)


@pytest.mark.parametrize(
    ("start", "detected"),
    [(19.9, False), (20.0, True), (21.0, True), (26.9, True), (27.0, False), (5.0, False)],
)
def test_the_window_runs_from_the_first_attacked_command_to_w_after_the_last(start: float, detected: bool) -> None:
    o = scoring.score(attacked([start]), RULE)
    assert o.detected is detected
    assert o.false_alarms == (0 if detected else 1)
    if detected:
        assert o.delay_s == pytest.approx(start - 20.0) and o.delay_s >= 0.0


def test_an_alert_before_the_attack_never_counts_even_with_a_later_one() -> None:
    o = scoring.score(attacked([10.0, 22.0, 50.0]), RULE)
    assert o.detected and o.delay_s == pytest.approx(2.0) and o.false_alarms == 2


def test_detect_within_is_a_parameter() -> None:
    assert not scoring.score(attacked([25.0]), Rule(1.0)).detected
    assert scoring.score(attacked([25.0]), Rule(5.0)).detected
    with pytest.raises(ValueError):
        Rule(-1.0)
    with pytest.raises(ValueError):
        Rule(float("nan"))


def test_window_is_clipped_to_the_end_of_the_run() -> None:
    o = scoring.score(attacked([], first=58.0, last=59.9, duration=60.0), RULE)
    assert o.exposure_s == pytest.approx(58.0)


def test_clean_runs_alarm_anywhere() -> None:
    o = scoring.score(Run("clean_maneuver", (1.0, 30.0), 60.0), RULE)
    assert not o.detected and o.false_alarms == 2 and o.exposure_s == 60.0


def test_a_detector_that_alarms_at_random_gets_a_high_fpr_and_a_low_adr() -> None:
    # one alarm per minute on average, uniformly at random, whatever happens: the window rule gives it
    # ~11 % ADR (P(an alarm in 6.9 s)); "any alarm after the attack start" would have given it ~48 %
    rng = np.random.default_rng(1)

    def alarms(duration: float) -> tuple[float, ...]:
        return tuple(sorted(rng.uniform(0.0, duration, size=rng.poisson(duration / 60.0))))

    outs = [scoring.score(attacked(list(alarms(60.0))), RULE) for _ in range(400)]
    outs += [scoring.score(Run("clean_maneuver", alarms(60.0), 60.0), RULE) for _ in range(400)]
    outs += [scoring.score(Run("clean_mission", alarms(600.0), 600.0), RULE) for _ in range(20)]
    s = scoring.summarize(outs)
    assert s["adr"] < 0.2 and s["adr_ci95"][1] < 0.25
    assert s["fpr"] > 0.5 and s["fpr_ci95"][0] > 0.5
    assert 50.0 < s["false_alarms_per_vehicle_hour"] < 70.0
    assert s["false_alarms_per_vehicle_hour_upper95"] > s["false_alarms_per_vehicle_hour"]
    old_rule = sum(1 for o in outs if o.run.kind == "attacked" and any(t >= 20.0 for t in o.run.starts)) / 400
    assert old_rule > 0.35  # what the unbounded rule used to report


def test_a_perfect_detector_summary() -> None:
    outs = [scoring.score(attacked([20.3]), RULE) for _ in range(10)]
    outs += [scoring.score(Run("clean_maneuver", (), 60.0), RULE) for _ in range(10)]
    outs.append(scoring.score(Run("attacked", (5.0,), 60.0, None), RULE))  # its trigger never fired
    s = scoring.summarize(outs)
    assert (s["adr"], s["detected"], s["attacked"], s["attacks_not_triggered"]) == (1.0, 10, 10, 1)
    assert s["delay_s"]["median"] == pytest.approx(0.3) and s["delay_s"]["p90"] == pytest.approx(0.3)
    assert s["fpr"] == 0.0 and s["false_alarms"] == 1  # the untriggered run's alert is a false alarm
    hours = (10 * (60.0 - 6.9) + 10 * 60.0 + 60.0) / 3600.0
    assert s["exposure_hours"] == pytest.approx(hours)
    assert s["false_alarms_per_vehicle_hour_upper95"] == pytest.approx(scoring.poisson_upper(1) / hours)
    assert s["exposure"]["attacked"]["runs"] == 11 and s["exposure"]["clean_maneuver"]["runs"] == 10


def test_extra_exposure_adds_false_alarms_but_no_adr() -> None:
    s = scoring.summarize([scoring.score(attacked([20.5]), RULE)],
                          extra_exposure=[scoring.score(attacked([50.0]), RULE)])
    assert s["attacked"] == 1 and s["adr"] == 1.0 and s["false_alarms"] == 1


def test_poisson_upper_limit_is_the_exact_one_sided_95() -> None:
    assert scoring.poisson_upper(0) == pytest.approx(-np.log(0.05))  # 2.996, the "rule of three"
    # classic table values of the one-sided 95 % upper limit
    for k, want in [(1, 4.744), (3, 7.754), (10, 16.962)]:
        assert scoring.poisson_upper(k) == pytest.approx(want, abs=1e-3)


def test_clopper_pearson() -> None:
    assert scoring.clopper_pearson(0, 10) == pytest.approx((0.0, 0.30850), abs=1e-4)
    assert scoring.clopper_pearson(10, 10) == pytest.approx((0.69150, 1.0), abs=1e-4)
    assert scoring.clopper_pearson(0, 0) is None


def test_the_rule_is_stated() -> None:
    text = Rule(3.0).statement()
    assert "3 s after the last" in text and "false alarm" in text and "0.95" in text


# --- alert starts -------------------------------------------------------------------------------------------


def alert(fp: str, kind: AlertKind, status: AlertStatus = AlertStatus.FIRING, vid: str = "sim-1") -> NewAlert:
    return NewAlert(fingerprint=fp, vehicle_id=vid, kind=kind, severity=Severity.CRITICAL, status=status,
                    starts_at_sim=0.0, starts_at=datetime(2024, 1, 1, tzinfo=UTC), summary="x")


def test_alert_starts_are_first_firing_decisions_per_fingerprint() -> None:
    events = [
        (3.0, alert("a", AlertKind.PHYSICS_RESIDUAL, AlertStatus.SUPPRESSED)),
        (4.0, alert("a", AlertKind.PHYSICS_RESIDUAL)),  # first firing: the start
        (9.0, alert("a", AlertKind.PHYSICS_RESIDUAL)),  # an update of the same alert
        (9.5, alert("a", AlertKind.PHYSICS_RESIDUAL, AlertStatus.RESOLVED)),
        (5.0, alert("b", AlertKind.ROUTE_WRONG_MANEUVER)),
        (6.0, alert("c", AlertKind.INTEGRITY_COMMAND_MISMATCH)),
        (7.0, alert("d", AlertKind.PHYSICS_TURN_SIGNATURE)),
        (8.0, alert("e", AlertKind.PHYSICS_RESIDUAL, vid="other")),
    ]
    got = eval_replay.alert_starts(events, "sim-1")
    # physics_ca: the physics and context-aware stages alone (no integrity alert), issue 8's insider view
    assert got == {"residual": [4.0], "route": [5.0], "integrity": [6.0], "paper_rule": [7.0],
                   "combined": [4.0, 5.0, 6.0, 7.0], "physics_ca": [4.0, 5.0, 7.0]}


# --- stratified maneuvers -----------------------------------------------------------------------------------


def records(per_class: int = 10, order: str = "lt,rt,ut") -> list[dict[str, Any]]:
    out = []
    for m in order.split(","):
        out += [{"maneuver": m, "completed": True, "gate_t": 20.0, "win_start": 100} for _ in range(per_class)]
    return out


@pytest.mark.parametrize("n", range(1, 13))
def test_stratification_is_balanced_and_covers_every_maneuver(n: int) -> None:
    recs = records()
    picks = eval_jobs.stratified_pick(recs, n, ("lt", "rt", "ut"), seed=0)
    counts = [sum(1 for i in picks if recs[i]["maneuver"] == m) for m in ("lt", "rt", "ut")]
    assert sum(counts) == n and len(set(picks)) == n
    assert max(counts) - min(counts) <= 1
    if n >= 3:
        assert min(counts) >= 1  # the first N are all left turns: the bug this replaces
    assert picks == eval_jobs.stratified_pick(recs, n, ("lt", "rt", "ut"), seed=0)


def test_stratification_depends_on_the_seed_and_honours_the_choice() -> None:
    recs = records()
    draws = {tuple(eval_jobs.stratified_pick(recs, 6, ("lt", "rt", "ut"), seed=s)) for s in range(5)}
    assert len(draws) > 1
    picks = eval_jobs.stratified_pick(recs, 4, ("rt", "ut"), seed=3)
    assert {recs[i]["maneuver"] for i in picks} == {"rt", "ut"}


def test_stratification_skips_unusable_samples_and_says_when_too_few() -> None:
    recs = records(per_class=4)
    recs[0]["gate_t"] = None
    recs[1]["completed"] = False
    picks = eval_jobs.stratified_pick(recs, 6, ("lt", "rt", "ut"), seed=0)
    assert 0 not in picks and 1 not in picks
    with pytest.raises(ValueError, match="3 lt held-out maneuvers, the dataset has 2 usable"):
        eval_jobs.stratified_pick(recs, 9, ("lt", "rt", "ut"), seed=0)
    with pytest.raises(ValueError):
        eval_jobs.stratified_pick(recs, 3, ("lt", "xx"), seed=0)


def test_clean_only_rate_leaves_out_attacked_runs_and_sensitivity_covers_the_chosen_window() -> None:
    runs = [attacked([20.5]), attacked([30.0]), attacked([40.0])]
    clean = [Run("clean_mission", (), 3600.0)]

    def score_with(rule: Rule) -> dict[str, tuple[list[scoring.Outcome], list[scoring.Outcome]]]:
        return {"combined": ([scoring.score(r, rule) for r in [*runs, *clean]], [])}

    s = scoring.summarize(score_with(RULE)["combined"][0])
    assert s["false_alarms"] == 2 and s["clean_only"]["false_alarms"] == 0
    assert s["clean_only"]["hours"] == pytest.approx(1.0)
    assert s["clean_only"]["per_vehicle_hour_upper95"] == pytest.approx(scoring.poisson_upper(0))
    rows = scoring.sensitivity(score_with, Rule(7.0))
    assert [r["detect_within_s"] for r in rows] == [1.0, 2.0, 5.0, 7.0, 10.0, 20.0]
    assert [r["chosen"] for r in rows].count(True) == 1 and rows[3]["chosen"]
    adrs = [r["detectors"]["combined"]["adr"] for r in rows]
    fas = [r["detectors"]["combined"]["false_alarms"] for r in rows]
    assert adrs == sorted(adrs) and adrs[0] == pytest.approx(1 / 3) and adrs[-1] == 1.0  # 40 s - 21.9 s < 20 s
    assert fas == sorted(fas, reverse=True) and fas[-1] == 0
