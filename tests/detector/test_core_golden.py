"""The detector core answers as before the issue 9 speed work: every alert, residual step, route state and turn
verdict of a few lab drives (clean vans of each drivetrain, pulse, stealth, drift, maneuver swap, config spoof,
adverse plant, a perturbed stream) against the committed digest of the core of main at 4ce070b.

A deliberate change of the detector's behaviour (a new calibration, model, rule) changes the digest: rewrite it
with ``python -m tod_lab.core_golden freeze`` and say why in the commit. For bigger inputs and a field-by-field
diff of two trees' cores, see :mod:`tod_lab.core_golden`'s usage."""

from __future__ import annotations

import json

from tod_lab import core_golden


def test_the_core_answers_the_committed_digest() -> None:
    want = json.loads(core_golden.GOLDEN.read_text(encoding="utf-8"))
    got = json.loads(json.dumps(core_golden.digest(core_golden.run(core_golden.make(core_golden.TEST_SECONDS)))))
    assert got["errors"] == []
    kinds = {a["kind"] for _, _, a in got["alerts"]}
    assert {"physics.residual", "integrity.command_mismatch", "integrity.stream_gap", "integrity.config_change",
            "route.wrong_maneuver", "physics.turn_signature"} <= kinds  # the drives exercise every check
    found = core_golden.diff(want, got)
    assert not found, "\n".join(found)
