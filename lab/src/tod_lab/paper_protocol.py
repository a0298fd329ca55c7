"""The paper's protocol: FDI injected open loop into recorded clean driver inputs.

The paper took recorded clean drives and injected the attack into the recorded
steering command offline: nobody reacts to the attack. The attack splits of a
``tod dataset`` (``fdi1``, ``fdi2``, ``fdi1-stealth``, ``fdi2-stealth``) are
closed loop instead: the simulated operator sees the van swerve and steers
against it (the live threat). This module replays the paper's way:

- :func:`open_loop_trace`: an attacked sample's spec (its twin's mission, van,
  seeds and plant; its attack) driven by the recorded *sent* commands of its
  clean twin in the ``test`` split (:attr:`SimSpec.playback`). The commands go
  through the MITM's real relay, so the attack (trigger on the recorded
  steering, profile, stealth rewriting of echo and steering feedback) applies
  exactly as live, and through vehicle-sim's step loop; the operator's commands
  are the recording, tick for tick, whatever the van does;
- :func:`clean_open_loop_trace`: a clean ``test`` sample replayed the same way.
  It reproduces the recorded telemetry up to the float32 rounding of the
  recording (see :func:`clean_open_loop_trace`).

Each replay is :func:`~tod_lab.simulate.simulate` of one spec (the sample's own
noise and plant seeds), not a fleet: a fleet would draw other sensor noise.
The ``*_spec`` functions return the specs, e.g. to run them on a process pool.
"""

from __future__ import annotations

import dataclasses

from tod_lab.dataset import ATTACK_SPLITS, Dataset
from tod_lab.simulate import SimSpec, Trace, recorded_commands, simulate

CLEAN_SPLIT = "test"


def twin_of(ds: Dataset, config: str, split: str, i: int) -> int:
    """Index in the ``test`` split of the clean twin of attacked sample ``i`` of ``split``."""
    if split not in ATTACK_SPLITS:
        raise ValueError(f"split must be one of {', '.join(ATTACK_SPLITS)}, got {split!r}")
    data = ds.split(config, split)
    if not 0 <= i < data.n:
        raise IndexError(f"{config}/{split} has {data.n} samples, no {i}")
    twin = int(data.arrays["twin"][i])
    if twin < 0:
        raise ValueError(f"{config}/{split}/{i} has no clean twin")
    return twin


def recorded_playback_spec(ds: Dataset, config: str, i: int, spec: SimSpec) -> SimSpec:
    """``spec`` driven by the recorded sent commands of clean test sample ``i``."""
    sent = ds.split(config, CLEAN_SPLIT).sample("sent", i)
    return dataclasses.replace(spec, playback=recorded_commands(sent))


def open_loop_spec(ds: Dataset, config: str, split: str, i: int) -> SimSpec:
    """The spec of attacked sample ``i`` of ``split`` with its clean twin's recorded commands as playback."""
    twin = twin_of(ds, config, split, i)
    spec = ds.spec(config, split, i)
    clean = ds.spec(config, CLEAN_SPLIT, twin)
    if dataclasses.replace(spec, attacks=()) != clean:
        # the recording belongs to the twin's van, driver, seeds and mission: replaying it on another would
        # not be the paper's protocol
        raise ValueError(f"{config}/{split}/{i} is not its twin {config}/{CLEAN_SPLIT}/{twin} plus an attack")
    return recorded_playback_spec(ds, config, twin, spec)


def open_loop_trace(ds: Dataset, config: str, split: str, i: int) -> Trace:
    """Attacked sample ``i`` of ``split`` (fdi1, fdi2, fdi1-stealth, fdi2-stealth) the paper's way: its attack
    injected into its clean twin's recorded commands, open loop (no driver reaction)."""
    return simulate(open_loop_spec(ds, config, split, i))


def clean_open_loop_spec(ds: Dataset, config: str, i: int) -> SimSpec:
    return recorded_playback_spec(ds, config, i, ds.spec(config, CLEAN_SPLIT, i))


def clean_open_loop_trace(ds: Dataset, config: str, i: int) -> Trace:
    """Clean test sample ``i`` replayed open loop from its recorded commands (same van, same noise seed).

    Not bit-identical to the recording: a dataset stores the sent commands as float32, the live run sent
    float64, so the replayed steering and pedals differ by the float32 rounding (relative ~6e-8) and the
    telemetry by what that does to the dynamics (tiny: tested against the recorded telemetry with a tight
    tolerance). With the run's own float64 commands the replay is exact (``tests/lab``).
    """
    return simulate(clean_open_loop_spec(ds, config, i))
