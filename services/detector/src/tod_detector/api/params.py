"""Path and query parameter types shared by the detector's routers."""

from __future__ import annotations

import re
from collections.abc import Mapping
from datetime import datetime
from typing import Annotated, Any

from fastapi import Response
from pydantic import BaseModel, BeforeValidator

ALERT_ID_PATTERN = r"^[A-Za-z0-9_-]{1,64}$"
BAD_CURSOR = "not a cursor returned by this API (use next_cursor)"
_ISO_DATETIME = re.compile(r"^[0-9]{4}-[0-9]{2}-[0-9]{2}[Tt ][0-9]{2}:[0-9]{2}")


def _iso_only(value: object) -> object:
    """A date-time parameter must be an ISO-8601 date and time (pydantic alone also takes '0.5' as a Unix time)."""
    if isinstance(value, str) and not _ISO_DATETIME.match(value):
        raise ValueError("must be an ISO-8601 date-time such as 2026-05-01T12:00:00Z")
    return value


#: ISO-8601 date and time, any offset, naive = UTC; any year 1..9999 (the store clamps, never overflows)
IsoDateTime = Annotated[datetime, BeforeValidator(_iso_only)]


def reason(name: str, error: Mapping[str, Any]) -> str:
    """The 422 reason of one bad parameter: pydantic's message (one text for any bad cursor)."""
    return BAD_CURSOR if name == "cursor" else str(error.get("msg", ""))


def json_body(model: BaseModel) -> Response:
    """``model`` as the JSON response, serialized once by pydantic (the route declares it as its
    ``response_model`` for the schema). FastAPI would validate the returned model again and serialize it
    in a second thread-pool hop; a page of 100 alerts with their evidence traces is ~1 MB of JSON."""
    return Response(model.model_dump_json(), media_type="application/json")
