"""The compiled modules (tod_common.native): what runs, the same answers interpreted, and an edit never ignored."""

from __future__ import annotations

import importlib.machinery
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

from prometheus_client import CollectorRegistry

import tod_common.secoc
import tod_detector.core
from tod_common import native
from tod_detector import native as detector_native
from tod_detector.service import Metrics
from tod_lab import core_golden

GROUPS = (native.GROUP, detector_native.GROUP)
SUFFIX = importlib.machinery.EXTENSION_SUFFIXES[0]
PROBE = ("import logging, sys; logging.basicConfig(level=logging.WARNING, stream=sys.stdout); "
         "import tod_common.secoc, tod_detector.core as c; from tod_detector import native; s = native.status(); "
         "print('STATUS', s.mode, s.reason or '-', c.__file__)")


def _run(args: list[str], src: Path | None = None, native_env: str | None = None
         ) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ)
    env.pop(native.ENV, None)
    if native_env is not None:
        env[native.ENV] = native_env
    if src is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(src), env.get("PYTHONPATH", "")])
    return subprocess.run([sys.executable, *args], env=env, capture_output=True, text=True, timeout=300)


def _status_line(out: str) -> list[str]:
    (line,) = [ln for ln in out.splitlines() if ln.startswith("STATUS ")]
    return line.split()[1:]


def test_this_process_runs_what_the_builds_and_the_environment_say() -> None:
    builds, env = [native.inspect_build(g).state for g in GROUPS], os.environ.get(native.ENV, "").strip()
    st = detector_native.status()
    assert st.loaded == sum(len(g.modules) for g in GROUPS)  # the service imports every module of both groups
    if env == "0":
        assert (st.mode, st.reason) == ("interpreted", "forced")
    elif builds == ["compiled", "compiled"]:
        assert (st.mode, st.reason) == ("compiled", "")
        assert not str(tod_detector.core.__file__).endswith(".py")
        assert not str(tod_common.secoc.__file__).endswith(".py")
    else:
        assert env != "1"  # TOD_NATIVE=1 (make test) refuses to import anything but the builds
        assert st.mode in ("interpreted", "mixed") and st.reason in ("stale", "absent")
    reg = CollectorRegistry()
    Metrics(reg)
    assert reg.get_sample_value("tod_detector_core_build_info", {"mode": st.mode, "reason": st.reason}) == 1.0
    listed = _run(["-m", "tod_common.native_build", "status", "tod_common", "tod_detector"])
    assert listed.returncode == 0
    assert listed.stdout.split() == [w for g, b in zip(GROUPS, builds, strict=True) for w in (f"{g.package}:", b)]


def test_the_interpreted_core_answers_the_committed_digest() -> None:
    """The core this process runs is pinned by test_core_golden; the sources by the same digest here."""
    code = ("import json; from tod_lab import core_golden as g; from tod_detector import native; "
            "d = g.digest(g.run(g.make(g.TEST_SECONDS))); "
            "print('STATUS', native.status().mode); print('DIGEST', json.dumps(d))")
    done = _run(["-c", code], native_env="0")
    assert done.returncode == 0, done.stderr
    assert _status_line(done.stdout) == ["interpreted"]
    (line,) = [ln for ln in done.stdout.splitlines() if ln.startswith("DIGEST ")]
    want = json.loads(core_golden.GOLDEN.read_text(encoding="utf-8"))
    assert json.loads(line.removeprefix("DIGEST ")) == json.loads(json.dumps(want))


def test_an_edited_source_is_run_from_source_never_the_stale_build(tmp_path: Path) -> None:
    """Copies of the built packages: as built they run compiled; after a one-line edit of one detector module every
    module of its group runs from source (tod_common's build still loads) with a warning naming the file, and
    TOD_NATIVE=1 refuses it."""
    assert [native.inspect_build(g).state for g in GROUPS] == ["compiled"] * 2, "needs the builds: `make native`"
    src = tmp_path / "src"
    for g in GROUPS:
        pkg = g.package_dir()
        shutil.copytree(pkg, src / g.package, ignore=shutil.ignore_patterns("__pycache__"))
        for lib in pkg.parent.glob(g.name + "__mypyc*"):
            shutil.copy2(lib, src / lib.name)
    mode, reason, where = _status_line(_run(["-c", PROBE], src).stdout)
    assert (mode, reason) == ("compiled", "-") and where.startswith(str(src)) and not where.endswith(".py")

    with (src / "tod_detector" / "factors.py").open("a", encoding="utf-8") as f:
        f.write("\n# an edit after the build\n")
    done = _run(["-c", PROBE], src)
    mode, reason, where = _status_line(done.stdout)
    assert (mode, reason) == ("mixed", "stale") and where == str(src / "tod_detector" / "core.py")
    assert "tod_detector: the compiled build does not match factors.py" in done.stdout
    assert "make native" in done.stdout

    refused = _run(["-c", PROBE], src, native_env="1")
    assert refused.returncode != 0 and "ImportError" in refused.stderr and "make native" in refused.stderr


def test_inspect_build_tells_absent_compiled_and_stale_apart(tmp_path: Path) -> None:
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    group = native.Group("pkg", ("pkg.a", "pkg.b", "pkg.c"), "pkg_native")
    for m in group.modules:
        native.source_of(m, pkg).write_text(f"X = {m!r}\n", encoding="utf-8")
    assert native.inspect_build(group, pkg) == native.Build("absent")
    (pkg / ("a" + SUFFIX)).write_bytes(b"")
    assert native.inspect_build(group, pkg) == native.Build("stale", group.modules)  # no manifest, b and c unbuilt
    for name in "bc":
        (pkg / (name + SUFFIX)).write_bytes(b"")
    manifest = {m: native.digest_of(native.source_of(m, pkg)) for m in group.modules}
    (pkg / native.MANIFEST).write_text(json.dumps({"modules": manifest}), encoding="utf-8")
    assert native.inspect_build(group, pkg) == native.Build("compiled")
    native.source_of("pkg.b", pkg).write_text("X = 'edited'\n", encoding="utf-8")
    assert native.inspect_build(group, pkg) == native.Build("stale", ("pkg.b",))
    (pkg / native.MANIFEST).write_text("{not json", encoding="utf-8")
    assert native.inspect_build(group, pkg) == native.Build("stale", group.modules)
