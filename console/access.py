"""Who may open the console: the access token, the presenter's token, and the page a tab
without the right token gets.

A tab opens `http://HOST:PORT/?token=TOKEN`; the front (console/front.py) answers that
request with a cookie holding the token and a redirect to the same page without it, so the
token leaves the address bar and rides on every later request, the websocket handshake
included (viser's client drops the query string from its websocket URL, a same-origin
cookie is sent). Tokens are compared in constant time (hmac.compare_digest).

In `--shared` mode with a presenter token, a tab whose token is the presenter's is the
presenter; every other admitted tab is a viewer. The front tells the worker which with the
`X-Auv-Role` header, which it strips from what the client sent.
"""

from __future__ import annotations

import enum
import hmac
import html
import secrets
from dataclasses import dataclass
from http.cookies import CookieError, SimpleCookie
from urllib.parse import parse_qsl, urlencode, urlsplit, urlunsplit

TOKEN_ENV = "AUV_CONSOLE_TOKEN"
COOKIE = "auv_console_token"
QUERY = "token"
ROLE_HEADER = "X-Auv-Role"
NOTICE_HEADER = "X-Auv-Notice"  # the front's word to a worker about this tab
LOST_NOTICE = "worker-lost"  # the tab's previous session died with its worker
AUTO = "auto"
MIN_TOKEN_CHARS = 8
MAX_TOKEN_CHARS = 256
TOKEN_CHARS = frozenset("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789-_.~")


class Role(enum.Enum):
    OPERATOR = "operator"  # a per-tab session, or `--shared` without a presenter token
    PRESENTER = "presenter"
    VIEWER = "viewer"


def check_token(token: str, flag: str) -> str:
    """`token` if it is usable in a URL and cookie; ValueError naming what is allowed."""
    if not MIN_TOKEN_CHARS <= len(token) <= MAX_TOKEN_CHARS:
        raise ValueError(
            f"{flag} must be {MIN_TOKEN_CHARS}..{MAX_TOKEN_CHARS} characters, not {len(token)}"
        )
    if not set(token) <= TOKEN_CHARS:
        raise ValueError(f"{flag} may hold only letters, digits and - _ . ~")
    return token


def resolve_token(flag: str | None, environ: dict[str, str]) -> str | None:
    """The access token from `--token` (or AUV_CONSOLE_TOKEN); `auto` makes a random one."""
    token = flag if flag is not None else environ.get(TOKEN_ENV) or None
    if token is None:
        return None
    return chosen_token(token, "--token" if flag is not None else TOKEN_ENV)


def chosen_token(value: str, name: str) -> str:
    """`value` checked, or a random token if it is `auto`."""
    return secrets.token_urlsafe(16) if value == AUTO else check_token(value, name)


@dataclass(frozen=True)
class Access:
    token: str | None = None
    presenter_token: str | None = None

    @property
    def open(self) -> bool:
        """Anyone who can reach the port may join."""
        return self.token is None and self.presenter_token is None

    def role(self, presented: str | None) -> Role | None:
        """The role a request with this token gets; None if it may not join."""
        if self.presenter_token is not None and _same(presented, self.presenter_token):
            return Role.PRESENTER
        if self.token is not None and not _same(presented, self.token):
            return None
        return Role.VIEWER if self.presenter_token is not None else Role.OPERATOR

    def url_token(self) -> str | None:
        """The token the printed URL carries (every participant's, not the presenter's)."""
        return self.token


def _same(presented: str | None, expected: str) -> bool:
    return presented is not None and hmac.compare_digest(
        presented.encode("utf-8", "replace"), expected.encode()
    )


def query_token(target: str, name: str = QUERY) -> str | None:
    """The `name` (by default `token`) query parameter of a request target, if any."""
    for key, value in parse_qsl(urlsplit(target).query, keep_blank_values=True):
        if key == name:
            return value
    return None


def without_token(target: str) -> str:
    """The request target with its `token` parameter removed (for the redirect)."""
    parts = urlsplit(target)
    kept = [(k, v) for k, v in parse_qsl(parts.query, keep_blank_values=True) if k != QUERY]
    return urlunsplit(("", "", parts.path or "/", urlencode(kept), ""))


def cookie_token(cookie_header: str | None, name: str = COOKIE) -> str | None:
    """The value of cookie `name` (the token's by default) in a Cookie header."""
    if not cookie_header:
        return None
    jar = SimpleCookie()
    try:
        jar.load(cookie_header)
    except CookieError:
        return None
    morsel = jar.get(name)
    return morsel.value if morsel is not None else None


def set_cookie(token: str) -> str:
    """The Set-Cookie value that keeps `token` for this site (script-proof, same-site)."""
    return f"{COOKIE}={token}; Path=/; HttpOnly; SameSite=Strict"


TOKEN_PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>Access token required</title>
<style>body{{font-family:system-ui,sans-serif;background:#1a1b1e;color:#e9ecef;
display:flex;align-items:center;justify-content:center;height:100vh;margin:0}}
main{{max-width:34rem;padding:2rem;border:1px solid #2bb3c0;border-radius:8px}}
code{{color:#2bb3c0}}</style></head>
<body><main><h1>Access token required</h1>
<p>This mission console is protected by an access token. {reason}</p>
<p>Open the link your instructor gave you; it looks like
<code>http://{host}/?token=&hellip;</code></p></main></body></html>
"""


def token_page(host: str, had_token: bool) -> bytes:
    reason = (
        "The token in this link is not the right one."
        if had_token
        else "This link carries no token."
    )
    return TOKEN_PAGE.format(reason=reason, host=html.escape(host or "HOST:PORT")).encode()
