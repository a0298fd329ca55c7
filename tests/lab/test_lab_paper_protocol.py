"""tod_lab.paper_protocol: the paper's open-loop FDI on recorded clean driver inputs, on a small dataset.

An attacked open-loop trace is the attacked record's spec driven by its clean twin's recorded sent commands:
the attack modifies exactly the commands where the MITM's trigger fires on the recorded steering, the sent
commands are the recording (no driver reaction, unlike the closed-loop attacked sample), stealth rewrites the
echo, and a clean replay reproduces the recorded telemetry.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest

from tod_detector.features import RAW_FIELDS
from tod_lab.dataset import Dataset, generate, load
from tod_lab.maneuvers import trace_arrays
from tod_lab.paper_protocol import clean_open_loop_trace, open_loop_spec, open_loop_trace, twin_of
from tod_lab.simulate import Trace
from tod_mitm_proxy.attacks import apply_to_series
from tod_proto import tod_pb2
from tod_vehicle_sim.params import Config

CONFIG: Config = "ev2"


@pytest.fixture(scope="module")
def ds(tmp_path_factory: pytest.TempPathFactory) -> Dataset:
    out: Path = tmp_path_factory.mktemp("paper-ds")
    generate(out, seed=0, counts={"lt": 0, "rt": 0, "ut": 0}, test_counts={"lt": 2, "rt": 2, "ut": 1},
             attacks_per_set=2, configs=[CONFIG])
    return load(out)


def _cmds(msgs: Sequence[tod_pb2.ControlCommand]) -> npt.NDArray[np.float64]:
    return np.array([[c.steering_wheel_deg, c.accelerator_pct, c.brake_pct] for c in msgs], dtype=np.float64)


def _col(name: str) -> int:
    return RAW_FIELDS.index(name)


def _echo(tr: Trace) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]]:
    """(echo seq, echo steering) of every telemetry message that carries an echo."""
    pairs = [(m.echo.seq, m.echo.steering_wheel_deg) for m in tr.telemetry if m.HasField("echo")]
    return np.array([p[0] for p in pairs], dtype=np.int64), np.array([p[1] for p in pairs])


@pytest.mark.parametrize("split", ["fdi1", "fdi2"])
def test_open_loop_attack_hits_the_recorded_steering_where_the_trigger_fires(ds: Dataset, split: str) -> None:
    test = ds.split(CONFIG, "test")
    atk = ds.split(CONFIG, split)
    for i in range(atk.n):
        twin = twin_of(ds, CONFIG, split, i)
        rec_sent = test.sample("sent", twin).astype(np.float64)
        tr = open_loop_trace(ds, CONFIG, split, i)
        n = len(tr.telemetry)
        assert n == rec_sent.shape[0]  # the trace ends with the recording
        sent, deliv = _cmds(tr.sent), _cmds(tr.delivered)
        # no driver reaction: the operator's commands are the twin's recording, tick for tick
        assert np.array_equal(sent, rec_sent)
        # the attack where the MITM's trigger fires on the recorded steering, and nowhere else
        (spec_atk,) = ds.spec(CONFIG, split, i).attacks
        expect, active = apply_to_series(spec_atk, test.sample("t_sim", twin).tolist(), rec_sent[:, 0].tolist())
        att = np.array(tr.attacked)
        assert att.tolist() == active and att.sum() == 20  # a 2 s pulse at 10 Hz
        assert np.array_equal(deliv[:, 0], np.array(expect))
        eps = float(atk.arrays["magnitude_deg"][i])
        assert np.allclose(deliv[att, 0] - sent[att, 0], eps, atol=1e-3)
        assert np.array_equal(deliv[~att], sent[~att]) and np.array_equal(deliv[:, 1:], sent[:, 1:])
        # the closed-loop attacked sample of the same record: the driver reacts, its sent commands leave
        # the recording after the attack (and equal it before: same seeds)
        closed = atk.sample("sent", i).astype(np.float64)
        a0 = int(atk.arrays["attack_start"][i])
        assert a0 == int(np.flatnonzero(att)[0])
        assert np.array_equal(closed[:a0], rec_sent[:a0])
        m = min(closed.shape[0], rec_sent.shape[0])
        assert not np.array_equal(closed[a0:m, 0], rec_sent[a0:m, 0])
        assert np.abs(closed[a0:a0 + 40, 0] - rec_sent[a0:a0 + 40, 0]).max() > 1.0


def test_stealth_rewrites_the_echo_of_the_open_loop_attack(ds: Dataset) -> None:
    for point in ("fdi1", "fdi2"):
        for i in range(ds.split(CONFIG, point).n):
            plain = open_loop_trace(ds, CONFIG, point, i)
            stealth = open_loop_trace(ds, CONFIG, f"{point}-stealth", i)
            assert twin_of(ds, CONFIG, point, i) == twin_of(ds, CONFIG, f"{point}-stealth", i)
            # the same commands reach the van, so the physics is the same ...
            assert np.array_equal(_cmds(plain.delivered), _cmds(stealth.delivered))
            assert [m.yaw_rate_radps for m in plain.telemetry] == [m.yaw_rate_radps for m in stealth.telemetry]
            sent, deliv = _cmds(plain.sent), _cmds(plain.delivered)
            hit = np.flatnonzero(plain.attacked)
            # ... but only without stealth does the echo show the injected steering
            seq, echo = _echo(plain)
            assert np.array_equal(echo, deliv[seq, 0])
            on_hit = np.isin(seq, hit)
            assert on_hit.sum() == hit.size and np.all(np.abs(echo[on_hit] - sent[seq[on_hit], 0]) > 50.0)
            seq_s, echo_s = _echo(stealth)
            assert np.array_equal(seq_s, seq)
            assert np.array_equal(echo_s, sent[seq_s, 0])  # the operator's own values, attacked ticks included
            # and the steering feedback is corrected towards the operator's (the lag of the injected offset)
            fb = np.array([m.steering_wheel_deg for m in plain.telemetry])
            fb_s = np.array([m.steering_wheel_deg for m in stealth.telemetry])
            assert np.abs(fb - fb_s).max() > 50.0
            before = slice(0, int(hit[0]) + 1)  # the echo of the first attacked command arrives one tick later
            assert np.array_equal(fb[before], fb_s[before])


def test_a_clean_open_loop_replay_reproduces_the_recorded_telemetry(ds: Dataset) -> None:
    test = ds.split(CONFIG, "test")
    for i in range(test.n):
        tr = clean_open_loop_trace(ds, CONFIG, i)
        a = trace_arrays(tr)
        rec = test.sample("raw", i)
        assert a.n == rec.shape[0] and not any(tr.attacked)
        assert np.array_equal(a.t_sim, test.sample("t_sim", i))
        assert np.array_equal(a.sent, test.sample("sent", i))
        assert tr.completed == bool(test.arrays["completed"][i])
        # not bit-identical: the recording holds float32 commands, the live run sent float64 ones (see
        # clean_open_loop_trace); what that changes is a float32 ulp or so of the recorded telemetry (measured:
        # <= 1.2e-6 of a column's range, 3e-5 m, 3e-8 rad/s, 1e-6 m/s, 3e-5 deg), far below the sensor noise
        scale = np.maximum(np.abs(rec).max(axis=0), 1.0)
        rel = np.abs(a.raw - rec).max(axis=0) / scale
        assert np.all(rel < 1e-5), dict(zip(RAW_FIELDS, rel.tolist(), strict=True))
        assert np.abs(a.xy - test.sample("xy", i)).max() < 1e-3  # metres
        for name, tol in (("yaw_rate_radps", 1e-6), ("velocity_mps", 1e-5), ("steering_wheel_deg", 2e-4)):
            assert np.abs(a.raw[:, _col(name)] - rec[:, _col(name)]).max() < tol, name


def test_open_loop_spec_checks_its_inputs(ds: Dataset) -> None:
    spec = open_loop_spec(ds, CONFIG, "fdi1", 0)
    twin = twin_of(ds, CONFIG, "fdi1", 0)
    assert spec.playback is not None and len(spec.playback) == ds.split(CONFIG, "test").sample("sent", twin).shape[0]
    assert spec.attacks == ds.spec(CONFIG, "fdi1", 0).attacks
    with pytest.raises(ValueError, match="split must be one of"):
        twin_of(ds, CONFIG, "test", 0)
    with pytest.raises(IndexError):
        twin_of(ds, CONFIG, "fdi1", 99)
