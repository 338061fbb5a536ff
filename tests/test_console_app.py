"""The `auv-console` command: clear errors for bad input, the URL it really serves, and a
clean stop on SIGTERM and Ctrl-C."""

from __future__ import annotations

import re
import signal
import socket
import subprocess
import sys
import urllib.request
from pathlib import Path

import pytest

from console import app

TIMEOUT_S = 60.0


def run_console(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "console.app", *args],
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
    )


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (["--port", "70000"], ["--port", "outside 0..65535"]),
        (["--port", "eighty"], ["--port", "not a whole number"]),
        (["--max-sessions", "0"], ["--max-sessions", "outside 1..256"]),
        (["--scenario", "no_such_preset"], ["--scenario", "no_such_preset", "strong_current"]),
        (["--host", "256.1.1.1"], ["--host", "256.1.1.1"]),
        (["--bogus"], ["unrecognized arguments: --bogus"]),
    ],
)
def test_bad_input_is_one_clear_message(
    args: list[str], words: list[str], monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    """In-process (the exit status of the process is test_a_bad_scenario_file_names_the_field's):
    an exception escaping main would fail the test as a traceback would."""

    def started(*_: object) -> None:
        raise AssertionError(f"auv-console {args} started a server")

    monkeypatch.setattr(app, "stop_on_signals", started)
    try:
        code = app.main(args)
    except SystemExit as exited:  # argparse exits; main's own checks return
        code = exited.code
    err = capsys.readouterr().err
    assert code == 2, err
    for word in words:
        assert word in err


def test_a_bad_scenario_file_names_the_field(tmp_path: Path) -> None:
    scenario = tmp_path / "bad.toml"
    scenario.write_text("[gains]\nk_p = 99.0\n")
    result = run_console("--scenario", str(scenario))
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert "gains.k_p" in result.stderr and "99" in result.stderr


def start(*args: str) -> tuple[subprocess.Popen[str], int]:
    """Start the console; return it and the port it printed."""
    process = subprocess.Popen(
        [sys.executable, "-m", "console.app", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    assert process.stdout is not None
    for line in process.stdout:
        found = re.search(r"serving http://127\.0\.0\.1:(\d+)", line)
        if found:
            return process, int(found.group(1))
    raise AssertionError(f"no URL printed (exit {process.wait()})")


@pytest.mark.parametrize("stop_signal", [signal.SIGTERM, signal.SIGINT])
def test_serves_the_printed_url_and_stops_cleanly(stop_signal: signal.Signals) -> None:
    with socket.socket() as busy:  # the requested port is taken: viser moves on
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        taken = busy.getsockname()[1]
        process, port = start("--port", str(taken))
        try:
            assert port != taken
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=30) as page:
                assert page.status == 200
            process.send_signal(stop_signal)
            assert process.wait(timeout=TIMEOUT_S) == 0
            rest = process.stdout.read() if process.stdout else ""
            assert "stopped" in rest and "Traceback" not in rest
        finally:
            if process.poll() is None:
                process.kill()


def test_a_sigterm_as_soon_as_the_port_answers_still_stops_cleanly() -> None:
    """A health check can pass while viser is still starting; SIGTERM then must not kill."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    process = subprocess.Popen(
        [sys.executable, "-m", "console.app", "--port", str(port)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        while process.poll() is None:
            with socket.socket() as client:
                if client.connect_ex(("127.0.0.1", port)) == 0:
                    break
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=TIMEOUT_S) == 0
    finally:
        if process.poll() is None:
            process.kill()


def test_the_front_does_not_load_numba_and_a_first_step_does() -> None:
    """The front's modules never step the plant, so they spare numba (63 MB a process);
    the first step loads the compiled kernel (sim.plant_kernel)."""
    code = (
        "import sys; import console.app; front = 'numba' in sys.modules\n"
        "from sim import loop; from sim.config import preset; p = preset('paper').params\n"
        "loop.step(loop.init_state(p), None, p); print(front, 'numba' in sys.modules)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=TIMEOUT_S, check=True
    )
    assert out.stdout.split() == ["False", "True"]
