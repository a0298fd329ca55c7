"""The detector's REST server: :class:`tod_common.apiserver.ApiServer` (one server class for every service)."""

from __future__ import annotations

from tod_common.apiserver import ApiServer

__all__ = ["ApiServer"]
