"""Static assets: vehicle, diver and site meshes (GLB, body frame x fwd, y right, z down)
and the logo. A missing file gives None and the scene falls back to simple shapes. And
viser's page under the console's own title."""

from __future__ import annotations

import base64
import html
import sys
from functools import cache
from pathlib import Path

_CANDIDATES = (
    Path(__file__).resolve().parent.parent / "static",  # a source checkout
    Path(sys.prefix) / "share" / "auv-diver-console" / "static",  # an installed wheel
)


def static_file(name: str) -> Path | None:
    for folder in _CANDIDATES:
        path = folder / name
        if path.is_file():
            return path
    return None


@cache
def asset_bytes(name: str) -> bytes | None:
    path = static_file(name)
    return None if path is None else path.read_bytes()


LOGO_SVG = """<svg xmlns="http://www.w3.org/2000/svg" width="200" height="32" viewBox="0 0 200 32">
<circle cx="16" cy="16" r="14" fill="none" stroke="#2bb3c0" stroke-width="2.5"/>
<circle cx="16" cy="16" r="7" fill="none" stroke="#2bb3c0" stroke-width="1.5"
 stroke-dasharray="3 2"/>
<circle cx="16" cy="16" r="2.6" fill="#ffb000"/>
<circle cx="27.5" cy="9" r="2.6" fill="#f4f6f8"/>
<text x="38" y="21" font-family="Inter, Helvetica, Arial, sans-serif" font-size="14"
 font-weight="700" fill="#f4f6f8" letter-spacing="0.5">AUV · DIVER</text>
<text x="142" y="21" font-family="Inter, Helvetica, Arial, sans-serif" font-size="14"
 font-weight="400" fill="#2bb3c0">console</text>
</svg>"""


def logo_data_url() -> str:
    return "data:image/svg+xml;base64," + base64.b64encode(LOGO_SVG.encode()).decode()


VISER_TITLE = "<title>Viser</title>"  # in viser's built page, which has no setting for it


def retitled(page: str, title: str) -> str:
    """viser's page (its client, or a recording's HTML) with `title` in the browser's tab;
    unchanged if viser's title is not found once."""
    if page.count(VISER_TITLE) != 1:
        return page
    return page.replace(VISER_TITLE, f"<title>{html.escape(title)}</title>")
