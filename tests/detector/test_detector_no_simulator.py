"""The detector's physics model is its own: no module of it imports the simulator (``tod_vehicle_sim``)."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import tod_detector

SRC = Path(tod_detector.__file__).parent


def test_importing_every_detector_module_never_loads_the_simulator() -> None:
    code = (
        "import sys, pkgutil, importlib, tod_detector\n"
        "for m in pkgutil.walk_packages(tod_detector.__path__, 'tod_detector.'):\n"
        "    importlib.import_module(m.name)\n"
        "from tod_detector.residual import ResidualCalibration, ResidualDetector\n"
        "d = ResidualDetector(ResidualCalibration.load())\n"
        "d.on_command(0, 30.0, 10.0, 0.0)\n"
        "d.on_telemetry(0.1, 0, 'ev4', 5.0, 0.1, 0.5, [13.9] * 4)\n"
        "sim = sorted(m for m in sys.modules if m.split('.')[0] == 'tod_vehicle_sim')\n"
        "print(sim, 'tod_detector.core' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["[]", "True"]


def test_no_detector_source_file_imports_the_simulator() -> None:
    files = sorted(SRC.rglob("*.py"))
    assert len(files) > 10 and SRC / "residual.py" in files and SRC / "vehicle_spec.py" in files
    offenders = []
    for f in files:
        tree = ast.parse(f.read_text(encoding="utf-8"), filename=str(f))
        for node in ast.walk(tree):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            offenders += [f"{f.name}: {n}" for n in names if n.split(".")[0] == "tod_vehicle_sim"]
        if "importlib" in f.read_text(encoding="utf-8") and "tod_vehicle_sim" in f.read_text(encoding="utf-8"):
            offenders.append(f"{f.name}: dynamic import")
    assert offenders == []
