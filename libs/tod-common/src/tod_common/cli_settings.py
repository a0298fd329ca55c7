"""Service settings from the command line by pydantic-settings' own CLI support (no argparse mirror).

Every settings field is a ``--kebab-case`` flag, typed and documented from the field itself
(``--api-port int``, ``--time-scale float``; ``bool`` fields get ``--x`` / ``--no-x``; list fields
repeat: ``--connect A --connect B``). Precedence: flags, then the service's ``TOD_<SERVICE>_*``
environment, then the defaults. The historical short names stay as shortcuts
(:data:`COMMON_SHORTCUTS`: ``--connect`` and ``--listen`` for the Zenoh endpoints). An unknown
flag or a value that does not parse is refused by the parser (exit 2, with the usage); a value
that does not validate, or that the CLI source cannot decode (a list item with an unbalanced quote),
exits 2 naming the field (:func:`settings_from_cli`).

List items are split on commas (pydantic-settings' "lazy" list form: ``--connect a,b`` is two
endpoints); an item that holds a comma is given as a JSON list: ``--mission '["v=/a,b.geojson"]'``.
"""

from __future__ import annotations

import sys
from collections.abc import Mapping
from typing import TypeVar

from pydantic import ValidationError
from pydantic_settings import BaseSettings, SettingsError

S = TypeVar("S", bound=BaseSettings)

#: field flag -> the short names kept for it
COMMON_SHORTCUTS: Mapping[str, str | list[str]] = {"zenoh-connect": "connect", "zenoh-listen": "listen"}


def parse_cli(cls: type[S], argv: list[str] | None, prog: str,
              shortcuts: Mapping[str, str | list[str]] | None = None) -> S:
    """``cls`` from ``argv`` (default ``sys.argv[1:]``), the environment and the defaults; raises
    ``ValidationError`` for a bad value, ``SettingsError`` for a value the CLI source cannot decode and
    ``SystemExit(2)`` for a flag the parser refuses."""
    args = sys.argv[1:] if argv is None else list(argv)
    return cls(_cli_parse_args=args or False, _cli_kebab_case=True, _cli_implicit_flags=True,
               _cli_prog_name=prog, _cli_hide_none_type=True, _cli_avoid_json=True,
               _cli_shortcuts={**COMMON_SHORTCUTS, **(shortcuts or {})})


def settings_from_cli(cls: type[S], argv: list[str] | None, prog: str,
                      shortcuts: Mapping[str, str | list[str]] | None = None) -> S:
    """:func:`parse_cli`, a bad value exiting 2 with the field named (never a traceback)."""
    try:
        return parse_cli(cls, argv, prog, shortcuts)
    except (ValidationError, SettingsError) as exc:
        print(f"{prog}: invalid settings:\n{exc}", file=sys.stderr)
        raise SystemExit(2) from None
