"""The shipped nginx config (deploy/nginx-console.conf) in front of two `auv-console`
processes, all on loopback with Debian's nginx: every raw client gets its own session at
real time, spread over both, and a chromium tab works through nginx (and without the
token gets the token page only)."""

from __future__ import annotations

import asyncio
import shutil
import socket
import subprocess
import urllib.request
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
from browser import launch_chromium, open_viser_page, skip_unless_chromium
from test_console_sessions import sees_the_auv_move
from test_console_workers import TOKEN, Console, join, wait_until

ROOT = Path(__file__).resolve().parents[1]
NGINX = shutil.which("nginx") or "/usr/sbin/nginx"
# 24 clients (12 per console, the clients themselves on the same 2 cores) ran at RTF 0.54-0.56
# on the idle 2-core CI machine: 8 checks the routing and real time, not capacity
# (bench/bench_console.py measures that).
CLIENTS = 8
RTF_MIN = 0.97  # real time, with a little room for a loaded CI machine

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(
        not Path(NGINX).exists(), reason="nginx not installed (apt-get install nginx)"
    ),
]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def nginx_conf(tmp: Path, port: int, upstreams: list[int]) -> Path:
    """The shipped config with this test's listen port and replicas, in a minimal nginx.conf."""
    shipped = (ROOT / "deploy" / "nginx-console.conf").read_text()
    servers = "".join(f"    server 127.0.0.1:{p};\n" for p in upstreams)
    site = shipped.replace("    server console:8080 max_fails=2 fail_timeout=10s;\n", servers)
    site = site.replace("listen 8080;", f"listen 127.0.0.1:{port};")
    assert servers in site and f"127.0.0.1:{port}" in site, "the shipped config changed shape"
    (tmp / "site.conf").write_text(site)
    temp = {k: tmp / k for k in ("body", "proxy", "fastcgi", "uwsgi", "scgi")}
    for path in temp.values():
        path.mkdir()
    conf = tmp / "nginx.conf"
    conf.write_text(
        f"daemon off;\nworker_processes 1;\npid {tmp}/nginx.pid;\n"
        f"error_log {tmp}/error.log;\nevents {{ worker_connections 1024; }}\nhttp {{\n"
        f"  access_log off;\n  client_body_temp_path {temp['body']};\n"
        f"  proxy_temp_path {temp['proxy']};\n  fastcgi_temp_path {temp['fastcgi']};\n"
        f"  uwsgi_temp_path {temp['uwsgi']};\n  scgi_temp_path {temp['scgi']};\n"
        f"  include {tmp}/site.conf;\n}}\n"
    )
    return conf


class Proxied:
    def __init__(self, port: int, consoles: list[Console]) -> None:
        self.port, self.consoles = port, consoles
        self.ws = f"ws://127.0.0.1:{port}"


@pytest.fixture(scope="module")
def proxied(tmp_path_factory) -> Iterator[Proxied]:
    tmp = tmp_path_factory.mktemp("nginx")
    args = ("--workers", "1", "--max-sessions", "16", "--token", TOKEN)
    with ThreadPoolExecutor(2) as starting:  # both start at once
        consoles = list(starting.map(lambda _: Console(*args), "ab"))
    port = free_port()
    conf = nginx_conf(tmp, port, [c.port for c in consoles])
    nginx = subprocess.Popen([NGINX, "-p", str(tmp), "-c", str(conf)], stderr=subprocess.PIPE)
    try:
        assert wait_until(lambda: _answers(port), 20), (tmp / "error.log").read_text()
        yield Proxied(port, consoles)
    finally:
        nginx.terminate()
        nginx.wait(timeout=10)
        for console in consoles:
            console.stop()


def _answers(port: int) -> bool:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=2) as r:
            return r.status == 200
    except OSError:
        return False


@pytest.mark.solo  # real time
def test_raw_clients_through_nginx_each_get_a_session_at_real_time(proxied: Proxied) -> None:
    async def scenario() -> None:
        clients = [await join(proxied) for _ in range(CLIENTS)]
        moving = await asyncio.gather(*(c.wait_for(sees_the_auv_move, 60) for c in clients))
        assert all(moving)
        sessions = [c.health()["sessions"] for c in proxied.consoles]
        assert sum(sessions) == CLIENTS and min(sessions) >= CLIENTS // 4, sessions
        await asyncio.gather(*(c.receive_for(6.0) for c in clients))  # RTF over 2 s windows
        rtf = [c.health()["rtf_min"] for c in proxied.consoles]
        assert min(rtf) >= RTF_MIN, rtf
        for client in clients:
            await client.close()

    asyncio.run(scenario())


@skip_unless_chromium
@pytest.mark.browser
def test_a_chromium_tab_through_nginx_needs_the_token_and_then_works(
    proxied: Proxied, tmp_path: Path
) -> None:
    base = f"http://127.0.0.1:{proxied.port}/"
    with launch_chromium() as browser:
        page = browser.new_page()
        page.goto(base)
        page.get_by_text("Access token required").wait_for(state="visible", timeout=15000)
        assert page.locator("canvas").count() == 0
        page.screenshot(path=str(tmp_path / "token_page.png"))
        page = open_viser_page(browser, f"{base}?token={TOKEN}", ready_text="Mission")
        assert "token" not in page.url  # the token went into a cookie
        page.screenshot(path=str(tmp_path / "through_nginx.png"))
        assert wait_until(lambda: sum(c.health()["sessions"] for c in proxied.consoles) == 1)
