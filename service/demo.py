"""The demo page: ``GET /`` serves ``static/index.html``, ``/static/...`` its script and style.

Plain HTML, JavaScript and CSS with no build step and nothing from a CDN (the machines that
run the service may be offline). The page posts to ``/grasp`` from the browser and draws
the answer's ``corners`` on a canvas; the server adds no data to it.

The API key: with ``LLGD_API_KEY`` set, the page and its files are behind the key like
every route but ``/healthz`` and ``/readyz`` (``middleware.Gate`` applies it before any
route, this module makes no exception). A browser then opens the page through something
that adds ``Authorization: Bearer <key>`` (an authenticating reverse proxy, or a header
extension); the page's key field sends the key with its own calls to ``/grasp``.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import FastAPI
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

STATIC_DIR = Path(__file__).parent / "static"
# The page loads nothing but its own files and talks to nothing but this origin; pictures
# are shown from blob: URLs made of the user's chosen file.
CSP = ("default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' blob: data:; "
       "connect-src 'self'; form-action 'none'; base-uri 'none'; frame-ancestors 'none'")


def mount_demo(app: FastAPI) -> None:
    """Add ``GET /`` (the page) and ``/static`` (its files) to ``app``."""

    @app.get("/", include_in_schema=False)
    async def demo_page() -> FileResponse:
        return FileResponse(STATIC_DIR / "index.html", media_type="text/html",
                            headers={"Content-Security-Policy": CSP, "Cache-Control": "no-cache"})

    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")
