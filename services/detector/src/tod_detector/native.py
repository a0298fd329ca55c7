"""The detector's per-sample core compiled to C with mypyc, bit for bit the interpreted arithmetic (issue 9).

The modules in :data:`MODULES` (the core, its checks and the residual's plant model: the work every
telemetry sample does) are type-annotated Python that mypyc compiles into one C extension group
(``tod_detector_native__mypyc`` beside the package, plus one small extension per module next to its
source). The C code performs the same IEEE-754 double operations in the same order, and calls the same libm
``sin``/``cos``/``tan``/``exp``, as the interpreter does. The golden digest
(``tests/detector/test_core_golden.py``) pins this, compiled and interpreted.

Which one runs:

- ``python -m tod_detector.native_build build`` compiles them in place (``make native``; ``make install``, ``make test``
  and ``make demo`` run it; it does nothing when the build matches the sources). It needs a C compiler and mypy.
- A build is only loaded while it matches its sources. :func:`install_guard` is run by the package's
  ``__init__``; it compares each source's SHA-256 with the build's manifest. If any of them changed since the
  build (an edited checkout), every module of the group is imported from its source, and a warning says so.
  An edit is never silently ignored, and the group is never half compiled (an interpreted class cannot
  subclass a compiled one).
- ``TOD_DETECTOR_NATIVE=1`` requires the compiled core (an import error otherwise: ``make test`` sets it, so the
  compiled core is what its tests run). ``TOD_DETECTOR_NATIVE=0`` imports the sources whatever is built. The
  tests that replace a check's method to inject a fault run this way (``pytest -m interpreted``, the second run
  of ``make test``), because a compiled class's methods cannot be replaced.

:func:`status` says what the process runs (the detector logs it at start and exports it as
``tod_detector_core_build_info``).
"""

from __future__ import annotations

import hashlib
import importlib.abc
import importlib.machinery
import importlib.util
import json
import logging
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType

log = logging.getLogger("tod.detector")

PACKAGE = "tod_detector"
#: The modules compiled together (one group: classes of one may subclass another's).
MODULES: tuple[str, ...] = tuple(f"{PACKAGE}.{m}" for m in (
    "residual", "physics_stage", "core", "route_monitor", "integrity", "features", "factors", "reference"))
GROUP = "tod_detector_native"
MANIFEST = "_native.json"
ENV = "TOD_DETECTOR_NATIVE"



def package_dir() -> Path:
    """The directory of the ``tod_detector`` package (its sources; the build writes beside them)."""
    spec = importlib.util.find_spec(PACKAGE)
    assert spec is not None and spec.submodule_search_locations is not None
    return Path(next(iter(spec.submodule_search_locations)))


def source_of(module: str, pkg: Path) -> Path:
    return pkg / (module.rsplit(".", 1)[1] + ".py")


def digest_of(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def extension_of(module: str, pkg: Path) -> Path | None:
    name = module.rsplit(".", 1)[1]
    for suffix in importlib.machinery.EXTENSION_SUFFIXES:
        p = pkg / (name + suffix)
        if p.exists():
            return p
    return None


def _manifest(pkg: Path) -> dict[str, str]:
    try:
        doc = json.loads((pkg / MANIFEST).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    mods = doc.get("modules") if isinstance(doc, dict) else None
    return {str(k): str(v) for k, v in mods.items()} if isinstance(mods, dict) else {}


@dataclass(frozen=True)
class Build:
    """What is on disk: ``state`` is ``compiled`` (every module built from its current source), ``stale`` (a
    build whose sources changed since, or a partial one: not loaded), or ``absent``."""

    state: str
    changed: tuple[str, ...] = ()  # the modules whose source differs from the build's


def inspect_build(pkg: Path | None = None) -> Build:
    pkg = pkg or package_dir()
    built = [m for m in MODULES if extension_of(m, pkg) is not None]
    if not built:
        return Build("absent")
    manifest = _manifest(pkg)
    changed = tuple(m for m in MODULES
                    if extension_of(m, pkg) is None or manifest.get(m) != digest_of(source_of(m, pkg)))
    return Build("stale", changed) if changed else Build("compiled")


class _SourceFirst(importlib.abc.MetaPathFinder):
    """Imports the group's modules from their sources (forced, or the build is stale)."""

    def __init__(self, pkg: Path) -> None:
        self.pkg = pkg

    def find_spec(self, fullname: str, path: Sequence[str] | None = None,
                  target: ModuleType | None = None) -> importlib.machinery.ModuleSpec | None:
        if fullname not in MODULES:
            return None
        return importlib.util.spec_from_file_location(fullname, source_of(fullname, self.pkg))


_guard: _SourceFirst | None = None
_why_interpreted = ""


def install_guard() -> None:
    """Load the compiled group only if it matches its sources and ``TOD_DETECTOR_NATIVE`` is not ``0``
    (idempotent; the package's ``__init__`` runs it: one stat per module and, when a build exists, a hash of
    each source)."""
    global _guard, _why_interpreted
    if _guard is not None or any(m in sys.modules for m in MODULES):
        return
    pkg = package_dir()
    forced = os.environ.get(ENV, "").strip() == "0"
    build = inspect_build(pkg)
    if os.environ.get(ENV, "").strip() == "1" and build.state != "compiled":
        raise ImportError(f"{ENV}=1 asks for the compiled core, and it is {build.state} "
                          f"({', '.join(build.changed) or 'no build'}): run `make native`")
    if forced:
        _why_interpreted = "forced"
    elif build.state == "stale":
        _why_interpreted = "stale"
        log.warning("tod_detector: the compiled core does not match %s; running the sources (rebuild with "
                    "`make native`)", ", ".join(m.rsplit(".", 1)[1] + ".py" for m in build.changed))
    elif build.state == "absent":
        _why_interpreted = "absent"
    if forced or build.state == "stale":
        _guard = _SourceFirst(pkg)
        sys.meta_path.insert(0, _guard)


@dataclass(frozen=True)
class Status:
    mode: str  # "compiled", "interpreted" or "mixed" (the group's modules loaded so far)
    reason: str  # why interpreted: "forced" (TOD_DETECTOR_NATIVE=0), "stale", "absent"; "" when compiled
    loaded: int  # how many of the group's modules are imported


def status() -> Status:
    """What this process runs, from the group's modules imported so far."""
    mods = [sys.modules[m] for m in MODULES if m in sys.modules]
    compiled = sum(1 for m in mods if not str(getattr(m, "__file__", "") or "").endswith(".py"))
    mode = "compiled" if mods and compiled == len(mods) else "interpreted" if compiled == 0 else "mixed"
    return Status(mode, "" if mode == "compiled" else _why_interpreted, len(mods))
