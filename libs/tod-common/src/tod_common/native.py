"""Modules compiled to C with mypyc, loaded only while they match their sources (issue 9).

A *group* (:class:`Group`) is a package's type-annotated hot modules: ``tod_common``'s message authentication
(:data:`GROUP`) and ``tod_detector``'s per-sample core (``tod_detector.native.GROUP``). mypyc compiles each
group into one shared library beside its package (``<name>__mypyc``), plus one small extension per module next
to its source. mypyc turns a ``float`` expression into the same IEEE-754 double operations in the same order;
the detector's golden digest (``tests/detector/test_core_golden.py``) pins that the answers are the same bit for
bit, compiled and interpreted.

Which one runs:

- ``python -m tod_common.native_build build tod_common tod_detector`` compiles the groups in place
  (``make native``, run by ``make install``, ``make test`` and ``make demo``; it does nothing when a build matches
  its sources). It needs mypy and a C compiler.
- A build is loaded only while it matches its sources. :func:`install_guard` is run by each package's
  ``__init__``; it compares each source's SHA-256 with the build's manifest. If any of them changed since the
  build (an edited checkout), every module of the group is imported from its source, and a warning names the
  edited files. An edit is never silently ignored, and a group is never half compiled (an interpreted class
  cannot subclass a compiled one).
- ``TOD_NATIVE=1`` requires the builds (an import error otherwise): ``make test`` sets it, so the compiled code is
  what its tests run. ``TOD_NATIVE=0`` imports the sources whatever is built. The tests that replace a method of
  a compiled class to inject a fault run this way (``pytest -m interpreted``, the second run of ``make test``),
  because a compiled class's methods cannot be replaced.

:func:`status` says what a process runs (the detector logs it at start and exports it as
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

log = logging.getLogger("tod.native")

MANIFEST = "_native.json"
ENV = "TOD_NATIVE"


@dataclass(frozen=True)
class Group:
    """The modules of ``package`` compiled together (classes of one may subclass another's) into ``name``."""

    package: str
    modules: tuple[str, ...]  # full module names, each directly in the package
    name: str

    def package_dir(self) -> Path:
        """The package's directory (its sources; the build writes beside them)."""
        spec = importlib.util.find_spec(self.package)
        assert spec is not None and spec.submodule_search_locations is not None
        return Path(next(iter(spec.submodule_search_locations)))


#: tod_common's group: the authentication every message of every service passes (decode, verify, sign).
GROUP = Group("tod_common", ("tod_common.secoc",), "tod_common_native")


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


def inspect_build(group: Group, pkg: Path | None = None) -> Build:
    pkg = pkg or group.package_dir()
    built = {m: extension_of(m, pkg) for m in group.modules}
    if not any(built.values()):
        return Build("absent")
    manifest = _manifest(pkg)
    changed = tuple(m for m, ext in built.items()
                    if ext is None or manifest.get(m) != digest_of(source_of(m, pkg)))
    return Build("stale", changed) if changed else Build("compiled")


class _SourceFirst(importlib.abc.MetaPathFinder):
    """Imports a group's modules from their sources (forced, or the build is stale)."""

    def __init__(self, group: Group, pkg: Path) -> None:
        self.group, self.pkg = group, pkg

    def find_spec(self, fullname: str, path: Sequence[str] | None = None,
                  target: ModuleType | None = None) -> importlib.machinery.ModuleSpec | None:
        if fullname not in self.group.modules:
            return None
        return importlib.util.spec_from_file_location(fullname, source_of(fullname, self.pkg))


#: group name -> why it runs interpreted ("" when compiled), for the groups whose guard ran
_reasons: dict[str, str] = {}


def install_guard(group: Group) -> None:
    """Load ``group``'s build only if it matches its sources and ``TOD_NATIVE`` is not ``0`` (idempotent; the
    package's ``__init__`` runs it: one stat per module and, when a build exists, a hash of each source)."""
    if group.name in _reasons or any(m in sys.modules for m in group.modules):
        return
    pkg = group.package_dir()
    want = os.environ.get(ENV, "").strip()
    build = inspect_build(group, pkg)
    if want == "1" and build.state != "compiled":
        raise ImportError(f"{ENV}=1 asks for the compiled {group.package}, and its build is {build.state} "
                          f"({', '.join(build.changed) or 'nothing built'}): run `make native`")
    reason = "forced" if want == "0" else "" if build.state == "compiled" else build.state
    if build.state == "stale" and want != "0":
        log.warning("%s: the compiled build does not match %s; running the sources (rebuild with `make native`)",
                    group.package, ", ".join(m.rsplit(".", 1)[1] + ".py" for m in build.changed))
    if reason in ("forced", "stale"):
        sys.meta_path.insert(0, _SourceFirst(group, pkg))
    _reasons[group.name] = reason


@dataclass(frozen=True)
class Status:
    mode: str  # "compiled", "interpreted" or "mixed" (the groups' modules imported so far)
    reason: str  # why interpreted: "forced" (TOD_NATIVE=0), "stale", "absent" (the first group's); "" if compiled
    loaded: int  # how many of the groups' modules are imported


def status(*groups: Group) -> Status:
    """What this process runs of ``groups``, from their modules imported so far."""
    mods = [sys.modules[m] for g in groups for m in g.modules if m in sys.modules]
    compiled = sum(1 for m in mods if not str(getattr(m, "__file__", "") or "").endswith(".py"))
    mode = "compiled" if mods and compiled == len(mods) else "interpreted" if compiled == 0 else "mixed"
    reason = "" if mode == "compiled" else next((r for g in groups if (r := _reasons.get(g.name, ""))), "")
    return Status(mode, reason, len(mods))
