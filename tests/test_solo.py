"""tests/conftest.py: under pytest-xdist a `solo` test runs alone, the others side by side."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

TESTS = """
import json, os, time
import pytest

def spend(name, seconds):
    start = time.monotonic()
    time.sleep(seconds)
    with open(os.environ["SPANS"], "a") as out:
        out.write(json.dumps([name, start, time.monotonic()]) + "\\n")

@pytest.mark.parametrize("i", range(3))
def test_shared_before(i):
    spend(f"before{i}", 0.4)

@pytest.mark.solo
def test_alone():
    spend("solo", 0.6)

@pytest.mark.parametrize("i", range(3))
def test_shared_after(i):
    spend(f"after{i}", 0.4)
"""


def test_a_solo_test_overlaps_no_other_while_the_others_run_side_by_side(tmp_path: Path) -> None:
    shutil.copy(Path(__file__).with_name("conftest.py"), tmp_path / "conftest.py")
    (tmp_path / "pytest.ini").write_text("[pytest]\nmarkers =\n    solo: alone\n")
    (tmp_path / "test_spans.py").write_text(TESTS)
    spans_file = tmp_path / "spans.jsonl"
    command = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-n", "2"]
    env = {"SPANS": str(spans_file), "PATH": "/usr/bin:/bin"}
    done = subprocess.run([*command, str(tmp_path)], cwd=tmp_path, env=env, capture_output=True,
                          text=True, timeout=120)  # fmt: skip
    assert done.returncode == 0, done.stdout + done.stderr
    spans = {name: (start, end) for name, start, end in map(json.loads, spans_file.open())}
    assert len(spans) == 7
    solo = spans.pop("solo")
    assert all(end <= solo[0] or start >= solo[1] for start, end in spans.values())
    overlapping = sum(  # pairs of shared tests that ran at once: the workers did run side by side
        1 for a in spans.values() for b in spans.values() if a < b and b[0] < a[1]
    )
    assert overlapping >= 2
