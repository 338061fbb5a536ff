"""`?scenario=NAME` in the console's address: the tab's session runs that preset. The
front keeps the parameter in a cookie (viser's client drops the query string from its
websocket URL) and names it to the worker in a handshake header; only preset names pass."""

from __future__ import annotations

import asyncio
import http.client
from collections.abc import Iterator
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

import pytest
from browser import launch_chromium, open_viser_page, skip_unless_chromium
from console_testing import console_server, only_session, wait_for_label, ws_client_module
from test_console_sessions import wait_for_notification
from test_console_workers import TOKEN, Console

from console import url_scenario
from console.access import COOKIE
from console.export import export
from console.session import Session
from sim.config import PRESETS, load_text, preset

ARTIFACTS = Path(__file__).resolve().parent.parent / "artifacts"
UNKNOWN = "Unknown scenario in the address"


def _get(port: int, target: str, cookie: str = "") -> tuple[int, list[str], str | None]:
    """Status, Set-Cookie values and Location of one GET (redirects not followed)."""
    connection = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    try:
        connection.request("GET", target, headers={"Cookie": cookie} if cookie else {})
        answer = connection.getresponse()
        answer.read()
        cookies = answer.headers.get_all("Set-Cookie") or []
        return answer.status, cookies, answer.getheader("Location")
    finally:
        connection.close()


async def _tab(port: int, headers: dict[str, str]):
    client = await ws_client_module().connect(f"ws://127.0.0.1:{port}", headers=headers)
    client.ws.close_timeout = 1.0
    return client


async def _one_tab(server, asked: str) -> str:
    """Open a tab whose handshake names `asked`; check its session; its notice ("" if none)."""
    client = await _tab(server.port, {url_scenario.HEADER: asked})
    try:
        session = (await only_session(server))[1]
        expected = preset(asked) if asked in PRESETS else preset("paper")
        assert session.scenario.name == expected.name and session.params == expected.params
        notice = await wait_for_notification(client, UNKNOWN, 3.0 if asked in PRESETS else 30.0)
        assert client.gui[await wait_for_label(client, "Preset")].value == expected.name
        return notice
    finally:
        await client.close()


def test_a_preset_in_the_handshake_is_the_tabs_session_and_a_name_not_a_preset_is_refused():
    with console_server() as server:
        assert asyncio.run(_one_tab(server, "strong_current")) == ""
    for asked in ("no_such_preset", "..%2Fscenarios%2Fx.toml", "%2Fetc%2Fpasswd"):
        with console_server() as server:
            body = asyncio.run(_one_tab(server, asked))
        assert "not a preset" in body and "never a file" in body
        assert "default scenario, paper" in body and all(name in body for name in PRESETS)


def test_a_shared_console_ignores_the_address_scenario_with_a_notice() -> None:
    async def tab(server) -> str:
        client = await _tab(server.port, {url_scenario.HEADER: "strong_current"})
        try:
            return await wait_for_notification(client, "Scenario in the address ignored")
        finally:
            await client.close()

    with console_server(shared=True) as server:
        assert "one shared session" in asyncio.run(tab(server))
        assert server.sessions()[-1].params == preset("paper").params


def test_a_session_from_the_address_saves_under_its_preset_name_and_loads_back() -> None:
    scenario, notice = url_scenario.tab_scenario("strong_current", preset("paper"))
    assert notice is None
    session = Session(scenario)
    name, content = export(session._snapshot(), "scenario")
    assert name.startswith("strong_current-") and name.endswith("-scenario.toml")
    assert load_text(content.decode(), "toml", name).params == preset("strong_current").params


@pytest.fixture(scope="module")
def front() -> Iterator[Console]:
    console = Console("--workers", "1", "--token", TOKEN)
    try:
        yield console
    finally:
        console.stop()


def test_token_and_scenario_combine_through_the_front(front: Console) -> None:
    port, token = front.port, f"{COOKIE}={TOKEN}"
    status, cookies, location = _get(port, f"/?token={TOKEN}&scenario=strong_current")
    assert status == 303 and location == "/?scenario=strong_current"
    assert sorted(c.split(";")[0] for c in cookies) == sorted(
        [token, f"{url_scenario.COOKIE}=strong_current"]
    )
    both = f"{token}; {url_scenario.COOKIE}=strong_current"
    assert _get(port, "/?scenario=strong_current", both)[0] == 200  # the cookie agrees
    status, cookies, location = _get(port, "/", both)  # a plain address: the default
    assert status == 303 and location == "/" and "Max-Age=0" in cookies[0]

    async def tab() -> None:
        client = await _tab(port, {"Cookie": both})
        try:
            assert client.gui[await wait_for_label(client, "Preset")].value == "strong_current"
        finally:
            await client.close()

    asyncio.run(tab())


@pytest.mark.slow
@pytest.mark.browser
@skip_unless_chromium
def test_a_browser_opens_the_link_with_token_and_scenario(front: Console) -> None:
    with launch_chromium() as browser:
        url = f"http://127.0.0.1:{front.port}/?token={TOKEN}&scenario=strong_current"
        page = open_viser_page(browser, url, ready_text="Mission", timeout_s=60)
        address = urlsplit(page.url)
        assert address.path == "/" and "token" not in parse_qs(address.query)  # it left
        assert parse_qs(address.query)["scenario"] == ["strong_current"]
        page.get_by_role("tab", name="Data").click()
        page.get_by_text("0.35 m/s cross current").first.wait_for(state="visible")
        page.screenshot(path=str(ARTIFACTS / "url_scenario.png"))
