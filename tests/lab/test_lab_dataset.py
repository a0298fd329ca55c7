"""`tod dataset`: deterministic by seed, attacks from the MITM's own code, exact replay, documented format."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tod_detector.features import RAW_FIELDS, feature_names
from tod_lab import dataset
from tod_lab.cli import dataset_main
from tod_lab.maneuvers import WINDOW, spec_from_record, trace_arrays
from tod_lab.simulate import simulate
from tod_mitm_proxy.attacks import AttackSpec, apply_to_series

COUNTS = {"lt": 1, "rt": 1, "ut": 1}


def _gen(out: Path, jobs: int) -> dict[str, Any]:
    return dataset.generate(out, seed=3, counts=COUNTS, configs=["ev4"], test_counts=COUNTS, attacks_per_set=2,
                            jobs=jobs)


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("maneuvers")
    _gen(out, jobs=1)
    return out


def _strip(m: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in m.items() if k not in ("created", "timing", "code_version", "files")}


def test_generation_is_deterministic_by_seed(data_dir: Path, tmp_path: Path) -> None:
    m2 = _gen(tmp_path, jobs=2)  # also: the number of worker processes does not matter
    m1 = dataset.load(data_dir).manifest
    assert _strip(m1) == _strip(m2)
    for name in m1["files"]:
        with np.load(data_dir / name) as a, np.load(tmp_path / name) as b:
            assert sorted(a.files) == sorted(b.files)
            for k in a.files:
                np.testing.assert_array_equal(a[k], b[k], err_msg=f"{name}:{k}")
    other = dataset.generate(tmp_path / "other", seed=4, counts={"lt": 1}, configs=["ev4"], test_counts={},
                             attacks_per_set=0)
    assert other["samples"]["ev4"]["train"][0]["spec"] != m1["samples"]["ev4"]["train"][0]["spec"]


def test_layout_and_windows(data_dir: Path) -> None:
    ds = dataset.load(data_dir)
    m = ds.manifest
    assert m["counts"]["train"] == COUNTS and m["classes"] == ["lt", "rt", "ut"]
    assert set(m["files"]) == {f"ev4-{s}.npz" for s in dataset.SPLITS}
    tr = ds.split("ev4", "train")
    assert tr.n == 3 and tr.labels.tolist() == [0, 1, 2]
    assert list(tr.arrays["fields"]) == list(RAW_FIELDS)
    for s in ("A", "D"):
        assert tr.windows(s).shape == (3, WINDOW, len(feature_names(s)))
    for i in range(tr.n):
        n = tr.ticks(i).stop - tr.ticks(i).start
        assert tr.arrays["win_start"][i] >= 0 and tr.arrays["win_start"][i] + WINDOW <= n
        assert tr.arrays["win_start"][i] == tr.arrays["anchor"][i] - 20
        assert tr.arrays["completed"][i] and not tr.sample("attacked", i).any()
    seeds = {(r["spec"]["driver_seed"], r["spec"]["noise_seed"]) for s in ("train", "test")
             for r in m["samples"]["ev4"][s]}
    assert len(seeds) == 6  # held-out samples have their own seeds


def test_attacks_come_from_the_mitm_attack_model(data_dir: Path) -> None:
    ds = dataset.load(data_dir)
    for split in dataset.ATTACK_SPLITS:
        sp = ds.split("ev4", split)
        assert sp.n == 2
        for i, rec in enumerate(sp.records):
            (atk,) = [AttackSpec.model_validate(a) for a in rec["spec"]["attacks"]]
            assert atk.profile == "pulse" and atk.duration_s == 2.0
            assert atk.trigger.kind == ("turn_start" if split.startswith("fdi1") else "mid_turn")
            assert atk.stealth == split.endswith("stealth")
            assert 100.0 <= abs(atk.magnitude_deg) <= 250.0
            assert np.sign(atk.magnitude_deg) == (1.0 if rec["maneuver"] == "rt" else -1.0)
            # the relay's ground truth and delivered commands == the attack model run over the sent series
            sent = sp.sample("sent", i)
            alpha_hat, active = apply_to_series(atk, sp.sample("t_sim", i).tolist(), sent[:, 0].astype(float).tolist())
            np.testing.assert_array_equal(sp.sample("attacked", i), np.array(active))
            # (float32 storage: the relay computed alpha_hat from the float64 command)
            np.testing.assert_allclose(sp.sample("delivered", i)[:, 0], alpha_hat, rtol=0, atol=1e-4)
            assert int(np.count_nonzero(active)) == 20  # 2 s at 10 Hz
            # the attack falls inside the classification window (its clean twin's)
            assert rec["attacked_ticks_in_window"] == 20
            twin = ds.split("ev4", "test")
            assert sp.arrays["win_start"][i] == twin.arrays["win_start"][rec["twin"]]
            # identical to the clean twin until the attack starts
            k0 = int(sp.arrays["attack_start"][i])
            np.testing.assert_array_equal(sp.sample("raw", i)[:k0], twin.sample("raw", rec["twin"])[:k0])


def test_stealth_hides_the_attack_from_the_feedback_only(data_dir: Path) -> None:
    ds = dataset.load(data_dir)
    sw = RAW_FIELDS.index("steering_wheel_deg")
    echo = RAW_FIELDS.index("echo_steering_wheel_deg")
    phys = [RAW_FIELDS.index(n) for n in feature_names("D")]
    for point in (1, 2):
        off, on = ds.split("ev4", f"fdi{point}"), ds.split("ev4", f"fdi{point}-stealth")
        for i in range(off.n):
            assert on.records[i]["spec"]["attacks"][0]["magnitude_deg"] == off.records[i]["spec"]["attacks"][0][
                "magnitude_deg"]
            np.testing.assert_array_equal(off.sample("raw", i)[:, phys], on.sample("raw", i)[:, phys])
            k = np.flatnonzero(off.sample("attacked", i))
            fb = k + 1  # the telemetry after a modified command reports executing it
            sent = off.sample("sent", i)[k, 0]
            eps = abs(off.arrays["magnitude_deg"][i])
            assert np.max(np.abs(off.sample("raw", i)[fb, echo] - sent)) == pytest.approx(eps, abs=1e-3)
            assert np.max(np.abs(on.sample("raw", i)[fb, echo] - sent)) < 1e-3
            assert np.median(np.abs(off.sample("raw", i)[fb, sw] - sent)) > 0.5 * eps
            assert np.median(np.abs(on.sample("raw", i)[fb, sw] - sent)) < 0.2 * eps


def test_a_sample_replays_exactly(data_dir: Path) -> None:
    ds = dataset.load(data_dir)
    sp = ds.split("ev4", "fdi2-stealth")
    again = trace_arrays(simulate(spec_from_record(sp.records[0]["spec"])))
    np.testing.assert_array_equal(again.raw, sp.sample("raw", 0))
    np.testing.assert_array_equal(again.attacked, sp.sample("attacked", 0))
    assert ds.spec("ev4", "fdi2-stealth", 0).attacks == spec_from_record(sp.records[0]["spec"]).attacks


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="unknown classes"):
        dataset.class_sequence({"st": 3})
    with pytest.raises(ValueError, match="configuration"):
        dataset.generate("/nonexistent/never", configs=["ev3"])  # type: ignore[list-item]


def test_a_spec_record_round_trips_plant_driver_and_link() -> None:
    from dataclasses import replace

    from tod_lab.maneuvers import spec_from_record, spec_record
    from tod_lab.simulate import SimSpec
    from tod_operator_sim.mission import generate_mission

    base = SimSpec(mission=generate_mission(3, "sim-1"), driver_seed=4, noise_seed=5)
    assert "plant" not in spec_record(base)  # nominal records stay as they were
    rich = replace(base, plant="adverse", plant_seed=9, driver_profile="hesitant", link_outages=((1.0, 2.5),))
    back = spec_from_record(json.loads(json.dumps(spec_record(rich))))
    assert (back.plant, back.plant_seed, back.driver_profile, back.link_outages) == (
        "adverse", 9, "hesitant", ((1.0, 2.5),))
    assert spec_from_record(spec_record(base)) == base


def test_the_dataset_command_records_its_plant_and_soak(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "d"
    assert dataset_main(["--out", str(out), "--configs", "ev4", "--counts", "1,0,0", "--test-counts", "1,0,0",
                         "--attacks", "0", "--plant", "adverse", "--soak-hours", "0.04", "--jobs", "1",
                         "--quiet"]) == 0
    assert "wrote 3 samples" in capsys.readouterr().err  # train, test and one soak mission
    ds = dataset.load(out)
    assert ds.manifest["plant"] == "adverse" and ds.manifest["driver_profile"] == "drawn"
    assert ds.manifest["schema"] == dataset.SCHEMA and ds.manifest["soak"]["missions"] == 1
    soak = ds.manifest["samples"]["ev4"]["soak"]
    assert len(soak) == 1 and soak[0]["spec"]["plant"] == "adverse" and soak[0]["sim_s"] > 60.0
    assert int(ds.split("ev4", "soak").labels[0]) == -1
    assert ds.manifest["samples"]["ev4"]["train"][0]["spec"]["plant"] == "adverse"
    for bad in (["--plant", "icy"], ["--soak-hours", "-1"], ["--soak-hours", "x"], ["--jobs", "0"]):
        with pytest.raises(SystemExit) as ei:
            dataset_main(["--out", str(tmp_path / "never"), *bad])
        assert ei.value.code == 2, bad
    assert not (tmp_path / "never").exists()
