"""``python -m tod_detector.native_build build|clean|status``: compile the detector's core with mypyc (issue 9).

The build tool of :mod:`tod_detector.native` (which says what it compiles and when a build is loaded); it needs
mypy (its mypyc) and a C compiler, the service never imports it. ``make native`` runs ``build``, which does
nothing when the build matches the sources.
"""

from __future__ import annotations

import argparse
import importlib.machinery
import json
import os
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

from tod_detector.native import (
    GROUP,
    MANIFEST,
    MODULES,
    Build,
    digest_of,
    extension_of,
    inspect_build,
    package_dir,
    source_of,
)

#: mypy's configuration for the build: the repository's own (strict, for the type check) is not the compiler's.
_MYPY_CONFIG = "[mypy]\nignore_missing_imports = True\n"


def build(pkg: Path | None = None, *, force: bool = False) -> Build:
    """Compile :data:`MODULES` in place unless the build already matches the sources; returns the new state."""
    pkg = pkg or package_dir()
    if not force and inspect_build(pkg).state == "compiled":
        return Build("compiled")
    from mypyc.build import mypycify  # the compiler: a build dependency only
    from setuptools import setup  # type: ignore[import-untyped]

    root = pkg.parent
    rel = [str(source_of(m, pkg).relative_to(root)) for m in MODULES]
    digests = {m: digest_of(source_of(m, pkg)) for m in MODULES}
    clean(pkg)
    cwd = os.getcwd()
    with tempfile.TemporaryDirectory(prefix="tod-native-") as tmp:
        cfg = Path(tmp) / "mypy.ini"
        cfg.write_text(_MYPY_CONFIG, encoding="utf-8")
        os.chdir(root)
        try:
            exts = mypycify(["--config-file", str(cfg), *rel], opt_level="3", group_name=GROUP,
                            target_dir=str(Path(tmp) / "c"))
            setup(name=GROUP, ext_modules=exts, script_name="setup.py",
                  script_args=["-q", "build_ext", "--inplace", "--build-temp", str(Path(tmp) / "obj"),
                               "--build-lib", str(Path(tmp) / "lib")])
        except SystemExit as exc:  # setuptools and mypyc report a failed build by exiting
            raise RuntimeError(f"mypyc build failed ({exc.code}); see the compiler output above") from None
        finally:
            os.chdir(cwd)
    (pkg / MANIFEST).write_text(json.dumps({"group": GROUP, "built_at": time.strftime("%Y-%m-%dT%H:%M:%SZ",
                                                                                       time.gmtime()),
                                            "modules": digests}, indent=1) + "\n", encoding="utf-8")
    return inspect_build(pkg)


def clean(pkg: Path | None = None) -> list[Path]:
    """Remove the build (every module is then imported from its source); returns what was removed."""
    pkg = pkg or package_dir()
    gone = [p for m in MODULES if (p := extension_of(m, pkg)) is not None]
    gone += [pkg.parent / (GROUP + "__mypyc" + s) for s in importlib.machinery.EXTENSION_SUFFIXES
             if (pkg.parent / (GROUP + "__mypyc" + s)).exists()]
    gone += [pkg / MANIFEST] if (pkg / MANIFEST).exists() else []
    for p in gone:
        p.unlink()
    return gone


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tod_detector.native_build",
                                description=(__doc__ or "").split("\n\n")[0])
    p.add_argument("command", choices=("build", "clean", "status"))
    p.add_argument("--force", action="store_true", help="rebuild even when the build matches the sources")
    ns = p.parse_args(argv)
    pkg = package_dir()
    if ns.command == "clean":
        for path in clean(pkg):
            print(f"removed {path}")
        return 0
    if ns.command == "build":
        t0 = time.monotonic()
        try:
            got = build(pkg, force=ns.force)
        except RuntimeError as exc:
            print(f"tod_detector.native_build: {exc}", file=sys.stderr)
            return 1
        print(f"tod_detector.native_build: {got.state} ({len(MODULES)} modules, {time.monotonic() - t0:.0f} s) "
              f"in {pkg}")
        return 0 if got.state == "compiled" else 1
    b = inspect_build(pkg)
    print(f"{b.state}" + (f" (changed: {', '.join(b.changed)})" if b.changed else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
