"""The compiled core (tod_detector.native): what runs, the same answers interpreted, and an edit never ignored."""

from __future__ import annotations

import importlib.machinery
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

from prometheus_client import CollectorRegistry

import tod_detector.core
from tod_detector import native
from tod_detector.service import Metrics
from tod_lab import core_golden

SRC = native.package_dir().parent
SUFFIX = importlib.machinery.EXTENSION_SUFFIXES[0]
PROBE = ("import logging, sys; logging.basicConfig(level=logging.WARNING, stream=sys.stdout); "
         "import tod_detector.core as c; from tod_detector import native; s = native.status(); "
         "print('STATUS', s.mode, s.reason or '-', c.__file__)")


def _run(code: str, src: Path | None = None, native_env: str | None = None) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ)
    env.pop(native.ENV, None)
    if native_env is not None:
        env[native.ENV] = native_env
    if src is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(src), env.get("PYTHONPATH", "")])
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)


def _status_line(out: str) -> list[str]:
    (line,) = [ln for ln in out.splitlines() if ln.startswith("STATUS ")]
    return line.split()[1:]


def test_this_process_runs_the_core_the_build_and_the_environment_say() -> None:
    build, env = native.inspect_build(), os.environ.get(native.ENV, "").strip()
    st = native.status()
    assert st.loaded == len(native.MODULES)  # the service imports every module of the group
    if env == "0":
        assert (st.mode, st.reason) == ("interpreted", "forced")
    elif build.state == "compiled":
        assert (st.mode, st.reason) == ("compiled", "")
        assert not str(tod_detector.core.__file__).endswith(".py")
    else:
        assert env != "1"  # TOD_DETECTOR_NATIVE=1 (make test) refuses to import anything but the build
        assert (st.mode, st.reason) == ("interpreted", "stale" if build.state == "stale" else "absent")
    reg = CollectorRegistry()
    Metrics(reg)
    assert reg.get_sample_value("tod_detector_core_build_info", {"mode": st.mode, "reason": st.reason}) == 1.0


def test_the_interpreted_core_answers_the_committed_digest() -> None:
    """The compiled core is pinned by test_core_golden in this process; the sources by the same digest here."""
    code = ("import json; from tod_lab import core_golden as g; from tod_detector import native; "
            "d = g.digest(g.run(g.make(g.TEST_SECONDS))); "
            "print('STATUS', native.status().mode); print('DIGEST', json.dumps(d))")
    done = _run(code, native_env="0")
    assert done.returncode == 0, done.stderr
    assert _status_line(done.stdout) == ["interpreted"]
    (line,) = [ln for ln in done.stdout.splitlines() if ln.startswith("DIGEST ")]
    want = json.loads(core_golden.GOLDEN.read_text(encoding="utf-8"))
    assert json.loads(line.removeprefix("DIGEST ")) == json.loads(json.dumps(want))


def test_an_edited_source_is_run_from_source_never_the_stale_build(tmp_path: Path) -> None:
    """A copy of the built package: as built it runs compiled; after a one-line edit of one module every module
    runs from source with a warning naming it, and TOD_DETECTOR_NATIVE=1 refuses it."""
    assert native.inspect_build().state == "compiled", "needs the compiled core: run `make native` first"
    src = tmp_path / "src"
    shutil.copytree(native.package_dir(), src / native.PACKAGE, ignore=shutil.ignore_patterns("__pycache__"))
    for lib in SRC.glob(native.GROUP + "__mypyc*"):
        shutil.copy2(lib, src / lib.name)
    mode, reason, where = _status_line(_run(PROBE, src).stdout)
    assert (mode, reason) == ("compiled", "-") and where.startswith(str(src)) and not where.endswith(".py")

    with (src / native.PACKAGE / "factors.py").open("a", encoding="utf-8") as f:
        f.write("\n# an edit after the build\n")
    done = _run(PROBE, src)
    mode, reason, where = _status_line(done.stdout)
    assert (mode, reason) == ("interpreted", "stale") and where == str(src / native.PACKAGE / "core.py")
    assert "does not match factors.py" in done.stdout and "make native" in done.stdout

    refused = _run(PROBE, src, native_env="1")
    assert refused.returncode != 0 and "ImportError" in refused.stderr and "make native" in refused.stderr


def test_inspect_build_tells_absent_compiled_and_stale_apart(tmp_path: Path) -> None:
    pkg = tmp_path / native.PACKAGE
    pkg.mkdir()
    for m in native.MODULES:
        native.source_of(m, pkg).write_text(f"X = {m!r}\n", encoding="utf-8")
    assert native.inspect_build(pkg) == native.Build("absent")
    first, *rest = native.MODULES
    (pkg / (first.rsplit(".", 1)[1] + SUFFIX)).write_bytes(b"")
    assert native.inspect_build(pkg) == native.Build("stale", native.MODULES)  # no manifest, the rest not built
    for m in rest:
        (pkg / (m.rsplit(".", 1)[1] + SUFFIX)).write_bytes(b"")
    manifest = {m: native.digest_of(native.source_of(m, pkg)) for m in native.MODULES}
    (pkg / native.MANIFEST).write_text(json.dumps({"modules": manifest}), encoding="utf-8")
    assert native.inspect_build(pkg) == native.Build("compiled")
    native.source_of(rest[0], pkg).write_text("X = 'edited'\n", encoding="utf-8")
    assert native.inspect_build(pkg) == native.Build("stale", (rest[0],))
    (pkg / native.MANIFEST).write_text("{not json", encoding="utf-8")
    assert native.inspect_build(pkg) == native.Build("stale", native.MODULES)
