"""The operator console: static assets shipped in the package (no CDN, works offline), served by the detector.

:func:`mount` adds ``GET /`` (the single page) and ``/console/...`` (its scripts, styles and icons) to the
detector's app; the page itself reads only the public REST API and its event streams.
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

from fastapi import FastAPI
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

STATIC = Path(str(files("tod_detector.console") / "static"))


def mount(app: FastAPI) -> None:
    """Serve the console at ``/`` and its assets under ``/console/``."""

    @app.get("/", include_in_schema=False)
    def index() -> FileResponse:
        return FileResponse(STATIC / "index.html", media_type="text/html; charset=utf-8")

    app.mount("/console", StaticFiles(directory=STATIC), name="console")
