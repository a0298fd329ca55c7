"""The detector runs on onnxruntime and numpy only: importing all of it never loads torch."""

from __future__ import annotations

import subprocess
import sys


def test_detector_never_imports_torch() -> None:
    code = (
        "import sys, pkgutil, importlib, tod_detector\n"
        "for m in pkgutil.walk_packages(tod_detector.__path__, 'tod_detector.'):\n"
        "    importlib.import_module(m.name)\n"
        "from tod_detector.turn_model import shipped\n"
        "shipped('D').log_proba(__import__('numpy').zeros((2, 100, 21), dtype='float32'))\n"
        "print('torch' in sys.modules, 'onnxruntime' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["False", "True"]
