"""``python -m tod_common.native_build build|clean|status PACKAGE...``: compile packages' groups with mypyc.

The build tool of :mod:`tod_common.native` (which says what each group is and when a build is loaded). Each
PACKAGE declares its group as ``<PACKAGE>.native.GROUP``. ``make native`` runs ``build tod_common tod_detector``,
which does nothing for a group whose build matches its sources. It needs mypy (its mypyc) and a C compiler; no
service imports this module.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.machinery
import json
import os
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

from tod_common.native import MANIFEST, Build, Group, digest_of, extension_of, inspect_build, source_of

#: mypy's configuration for the build: the repository's own (strict, for the type check) is not the compiler's.
_MYPY_CONFIG = "[mypy]\nignore_missing_imports = True\n"


def group_of(package: str) -> Group:
    group = importlib.import_module(f"{package}.native").GROUP
    if not isinstance(group, Group):
        raise TypeError(f"{package}.native.GROUP is not a tod_common.native.Group")
    return group


def build(group: Group, *, force: bool = False) -> Build:
    """Compile ``group`` in place unless its build already matches the sources; returns the new state."""
    pkg = group.package_dir()
    if not force and inspect_build(group, pkg).state == "compiled":
        return Build("compiled")
    from mypyc.build import mypycify  # the compiler: a build dependency only
    from setuptools import setup  # type: ignore[import-untyped]

    root = pkg.parent
    rel = [str(source_of(m, pkg).relative_to(root)) for m in group.modules]
    digests = {m: digest_of(source_of(m, pkg)) for m in group.modules}
    clean(group)
    cwd = os.getcwd()
    with tempfile.TemporaryDirectory(prefix="tod-native-") as tmp:
        cfg = Path(tmp) / "mypy.ini"
        cfg.write_text(_MYPY_CONFIG, encoding="utf-8")
        os.chdir(root)
        try:
            exts = mypycify(["--config-file", str(cfg), *rel], opt_level="3", group_name=group.name,
                            target_dir=str(Path(tmp) / "c"))
            setup(name=group.name, ext_modules=exts, script_name="setup.py",
                  script_args=["-q", "build_ext", "--inplace", "--build-temp", str(Path(tmp) / "obj"),
                               "--build-lib", str(Path(tmp) / "lib")])
        except SystemExit as exc:  # setuptools and mypyc report a failed build by exiting
            raise RuntimeError(f"mypyc build of {group.package} failed ({exc.code}); see the output above") from None
        finally:
            os.chdir(cwd)
    (pkg / MANIFEST).write_text(json.dumps({"group": group.name, "built_at": time.strftime(
        "%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "modules": digests}, indent=1) + "\n", encoding="utf-8")
    return inspect_build(group, pkg)


def clean(group: Group) -> list[Path]:
    """Remove ``group``'s build (its modules are then imported from their sources); returns what was removed."""
    pkg = group.package_dir()
    gone = [p for m in group.modules if (p := extension_of(m, pkg)) is not None]
    libs = (pkg.parent / f"{group.name}__mypyc{s}" for s in importlib.machinery.EXTENSION_SUFFIXES)
    gone += [lib for lib in libs if lib.exists()]
    gone += [pkg / MANIFEST] if (pkg / MANIFEST).exists() else []
    for p in gone:
        p.unlink()
    return gone


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tod_common.native_build",
                                description=(__doc__ or "").split("\n\n")[0])
    p.add_argument("command", choices=("build", "clean", "status"))
    p.add_argument("packages", nargs="+", metavar="PACKAGE", help="packages whose <PACKAGE>.native.GROUP to build")
    p.add_argument("--force", action="store_true", help="rebuild even when a build matches its sources")
    ns = p.parse_args(argv)
    failed = 0
    for group in map(group_of, ns.packages):
        if ns.command == "clean":
            for path in clean(group):
                print(f"removed {path}")
        elif ns.command == "build":
            t0 = time.monotonic()
            try:
                got = build(group, force=ns.force)
            except RuntimeError as exc:
                print(f"tod_common.native_build: {exc}", file=sys.stderr)
                failed += 1
                continue
            failed += got.state != "compiled"
            print(f"{group.package}: {got.state} ({len(group.modules)} modules, {time.monotonic() - t0:.0f} s)")
        else:
            b = inspect_build(group)
            print(f"{group.package}: {b.state}" + (f" (changed: {', '.join(b.changed)})" if b.changed else ""))
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
