"""The web dashboard: plain HTML, CSS and JavaScript in ``static/`` (no build step, no network), served
by the API at ``/`` with a Content-Security-Policy that allows no inline script and no other origin.
The page talks to the same API as every client (``/api/v1``, the events WebSocket)."""

from __future__ import annotations

from pathlib import Path

from fastapi import FastAPI
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles

STATIC = Path(__file__).parent / "static"

#: Scripts, styles, images and connections from this origin only; no inline script, no framing.
CONTENT_SECURITY_POLICY = ("default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data: blob:; "
                           "connect-src 'self'; font-src 'self'; base-uri 'none'; form-action 'self'; "
                           "frame-ancestors 'none'")
HEADERS = {"Content-Security-Policy": CONTENT_SECURITY_POLICY, "X-Content-Type-Options": "nosniff",
           "Referrer-Policy": "no-referrer", "Cache-Control": "no-cache"}


def install_dashboard(app: FastAPI) -> None:
    """``/`` (the page) and ``/static/...`` (its scripts, styles and the vendored chart library)."""
    app.mount("/static", StaticFiles(directory=STATIC), name="dashboard-static")
    page = (STATIC / "index.html").read_text()

    @app.get("/", include_in_schema=False)
    def dashboard() -> HTMLResponse:
        return HTMLResponse(page, headers=HEADERS)
