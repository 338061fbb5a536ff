"""The workshop image's own install and start-up steps, without a Docker engine.

The Dockerfile's RUN pip line installs the repository (as .dockerignore filters it) into a
new virtualenv, its RUN python lines run there, its CMD starts the console (on loopback
instead of 0.0.0.0), and its HEALTHCHECK command must then succeed. The virtualenv finds
the dependencies in this suite's own install (pip still checks them against the pins):
every module of the package must import there and load nothing from it that
pyproject.toml does not declare, directly or through a dependency.
"""

import json
import os
import re
import shlex
import shutil
import socket
import subprocess
import sysconfig
import time
import venv
from fnmatch import fnmatch
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def dockerfile_instructions() -> dict[str, list[str]]:
    text = (ROOT / "Dockerfile").read_text().replace("\\\n", " ")
    found: dict[str, list[str]] = {}
    for line in text.splitlines():
        match = re.match(r"^(RUN|CMD|HEALTHCHECK|EXPOSE|USER|FROM)\s+(.*)$", line.strip())
        if match:
            found.setdefault(match[1], []).append(match[2])
    return found


def copy_context(dest: Path) -> None:
    """Copy the tracked files of the build context as .dockerignore filters them."""
    patterns = [
        p.strip().removeprefix("**/")
        for p in (ROOT / ".dockerignore").read_text().splitlines()
        if p.strip() and not p.startswith("#")
    ]
    tracked = subprocess.run(
        ["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout.split()
    for rel in tracked:
        parts = rel.split("/")
        if any(fnmatch(part, p) for part in parts for p in patterns):
            continue
        target = dest / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / rel, target)


def site_packages(env_dir: Path) -> Path:
    return next((env_dir / "lib").glob("python3*/site-packages"))


IMPORT_EVERYTHING = """
import importlib, json, pkgutil, sys, sysconfig
from importlib import metadata
import console, sim
for package in (console, sim):
    for module in pkgutil.walk_packages(package.__path__, package.__name__ + "."):
        importlib.import_module(module.name)
suite = sys.argv[1]
files = [getattr(m, "__file__", None) or "" for m in list(sys.modules.values())]
# the top-level name a file is installed under (scipy/..., yaml/..., _cffi_backend.so)
tops = {f[len(suite):].lstrip("/").split("/")[0].split(".")[0] for f in files
        if f.startswith(suite)}
owners = metadata.packages_distributions()
print(json.dumps(sorted({d for top in tops for d in owners.get(top, [top])})))
"""


def runtime_closure(requires: list[str]) -> set[str]:
    """The distributions that requirements `requires` need at run time: without extras (but
    with those a requirement asks for), transitively, by canonical name."""
    from importlib import metadata

    from packaging.requirements import Requirement
    from packaging.utils import canonicalize_name

    def needed(lines: list[str], extras: frozenset[str]) -> list[Requirement]:
        reqs = [Requirement(line) for line in lines]
        asked = {"", *extras}
        return [
            r for r in reqs if not r.marker or any(r.marker.evaluate({"extra": e}) for e in asked)
        ]

    seen: set[tuple[str, frozenset[str]]] = set()  # (distribution, extras asked of it)
    todo = needed(requires, frozenset())
    while todo:
        req = todo.pop()
        if (key := (canonicalize_name(req.name), frozenset(req.extras))) in seen:
            continue
        seen.add(key)
        todo += needed(metadata.requires(req.name) or [], key[1])
    return {name for name, _ in seen}


def installed_requires(env_dir: Path) -> list[str]:
    """The requirements of the package as installed in `env_dir` (not this suite's copy)."""
    from importlib import metadata

    (info,) = site_packages(env_dir).glob("auv_diver_console-*.dist-info")
    return metadata.Distribution.at(info).requires or []


def imports_only_declared_dependencies(python: Path, cwd: Path, env: dict) -> None:
    """Every module of console and sim imports in the new environment, and what they load
    from the suite's own install belongs to the package's run-time dependencies."""
    out = subprocess.run(
        [python, "-c", IMPORT_EVERYTHING, sysconfig.get_path("purelib")],
        cwd=cwd, env=env, capture_output=True, text=True, check=True, timeout=120,
    ).stdout  # fmt: skip
    from packaging.utils import canonicalize_name

    used = {canonicalize_name(d) for d in json.loads(out)}
    declared = runtime_closure(installed_requires(python.parent.parent))
    assert used, "nothing loaded from the dependencies"
    assert used <= declared, f"imported but not declared in pyproject.toml: {used - declared}"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_dockerfile_declares_a_non_root_healthy_console():
    found = dockerfile_instructions()
    assert found["FROM"][0].startswith("python:3.11-slim")
    assert found["EXPOSE"] == ["8080"] and found["USER"][0] not in ("root", "0")
    assert json.loads(found["CMD"][0]) == ["auv-console", "--host", "0.0.0.0", "--port", "8080"]
    assert "CMD" in found["HEALTHCHECK"][0]


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_image_install_and_start_up_steps_in_a_fresh_virtualenv(tmp_path):
    found = dockerfile_instructions()
    app = tmp_path / "app"
    copy_context(app)
    assert (app / "static" / "bluerov2_heavy.glb").is_file() and not (app / ".git").exists()
    env_dir = tmp_path / "venv"
    venv.create(env_dir, with_pip=True)
    bin_dir = env_dir / "bin"
    # The dependencies are found where this suite's own install put them (a path line, so
    # pip checks them against the pins but installs only the package; reinstalling them was
    # 40 s of CPU): `imports_only_declared_dependencies` checks that the package needs
    # nothing else from there, such as a test-only package.
    (site_packages(env_dir) / "suite_dependencies.pth").write_text(sysconfig.get_path("purelib"))
    env = {
        **os.environ,
        "PATH": f"{bin_dir}:{os.environ['PATH']}",
        "PIP_DISABLE_PIP_VERSION_CHECK": "1",
    }
    env.pop("VIRTUAL_ENV", None)
    pip_line = next(r for r in found["RUN"] if "pip install" in r)
    # The image's install line, with /app pointing here; the pip cache may serve wheels, and
    # no .pyc is written (the image sets PYTHONDONTWRITEBYTECODE; compiling the dependencies'
    # sources was a fifth of the test's CPU time).
    command = shlex.split(pip_line.replace("/app", str(app)).replace("--no-cache-dir", ""))
    command.append("--no-compile")
    subprocess.run(command, cwd=tmp_path, env=env, check=True, timeout=800, capture_output=True)
    assert (env_dir / "share" / "auv-diver-console" / "static" / "diver.glb").is_file()
    where = subprocess.run(
        [bin_dir / "python", "-c", "import console, sim; print(console.__file__, sim.__file__)"],
        cwd=tmp_path, env=env, capture_output=True, text=True, check=True,
    ).stdout.split()  # fmt: skip
    assert all(Path(f).is_relative_to(site_packages(env_dir)) for f in where), where
    imports_only_declared_dependencies(bin_dir / "python", tmp_path, env)
    for line in found["RUN"]:  # the image's other steps: numba's cache of the kernels
        if line.startswith("python "):
            subprocess.run(shlex.split(line), cwd=tmp_path, env=env, check=True, timeout=300)

    port = free_port()
    cmd = json.loads(found["CMD"][0])
    cmd[cmd.index("0.0.0.0")] = "127.0.0.1"  # network tests stay on loopback
    cmd[cmd.index("8080")] = str(port)
    health = json.loads(found["HEALTHCHECK"][0].split("CMD", 1)[1].strip())
    health = [h.replace("8080", str(port)) for h in health]
    server = subprocess.Popen(
        cmd, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    try:
        deadline = time.monotonic() + 60
        while True:
            check = subprocess.run(health, cwd=tmp_path, env=env, capture_output=True, timeout=10)
            if check.returncode == 0:
                break
            assert server.poll() is None, server.stdout.read()
            assert time.monotonic() < deadline, "the health check never passed"
            time.sleep(1.0)
    finally:
        server.terminate()
        try:
            out, _ = server.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            server.kill()
            out, _ = server.communicate()
    assert server.returncode == 0, out  # a clean stop on SIGTERM
    assert f"127.0.0.1:{port}" in out
