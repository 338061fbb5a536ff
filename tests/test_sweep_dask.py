"""`auv-sim sweep --cluster`: a real Dask scheduler and two workers on loopback.

The scheduler and the workers are the `dask` command of this venv, started here on
127.0.0.1 with free ports and no dashboard, and the workers import `sim` from this tree
(PYTHONPATH), as workers running the project's image would. Everything is torn down at the
end, with timeouts, whatever the test did.
"""

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sim import sweep
from sim.cli import main
from sim.config import preset, to_dict, validate
from sim.sweep import evaluate

pytestmark = pytest.mark.slow

ROOT = Path(__file__).absolute().parents[1]
DASK = str(Path(sys.executable).with_name("dask"))
START_TIMEOUT_S = 60


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LoopbackCluster:
    def __init__(self, folder: Path):
        self.folder = folder
        self.address = ""
        self.processes: list[subprocess.Popen] = []
        self.env = {**os.environ, "PYTHONPATH": str(ROOT)}

    def _start(self, name: str, *args: str) -> subprocess.Popen:
        log = (self.folder / f"{name}.log").open("w")
        process = subprocess.Popen(
            [DASK, *args, "--no-dashboard", "--dashboard-address", "127.0.0.1:0"],
            cwd=self.folder, env=self.env, stdout=log, stderr=subprocess.STDOUT,
            start_new_session=True,
        )  # fmt: skip
        self.processes.append(process)
        return process

    def start_scheduler(self) -> None:
        """On a port the OS picks (no race for a free port), read from the scheduler file;
        its HTTP server (which --no-dashboard alone leaves on 0.0.0.0:8787) on loopback."""
        info = self.folder / "scheduler.json"
        self._start("scheduler", "scheduler", "--host", "127.0.0.1", "--port", "0",
                    "--scheduler-file", str(info), "--no-show")  # fmt: skip
        deadline = time.monotonic() + START_TIMEOUT_S
        while not self.address:
            try:
                self.address = json.loads(info.read_text())["address"]
            except (OSError, ValueError, KeyError):
                if time.monotonic() > deadline:
                    pytest.fail("the Dask scheduler did not start: " + self._logs())
                time.sleep(0.1)

    def start_worker(self, name: str) -> subprocess.Popen:
        return self._start(name, "worker", self.address, "--name", name, "--nthreads", "1",
                           "--no-nanny", "--host", "127.0.0.1", "--death-timeout", "60",
                           "--local-directory", str(self.folder / name))  # fmt: skip

    def _logs(self) -> str:
        return str({p.name: p.read_text()[-2000:] for p in self.folder.glob("*.log")})

    def wait_for_workers(self, n: int) -> None:
        from distributed import Client

        deadline = time.monotonic() + START_TIMEOUT_S
        with Client(self.address, timeout=f"{START_TIMEOUT_S}s", set_as_default=False) as client:
            while len(client.scheduler_info()["workers"]) < n:
                if time.monotonic() > deadline:
                    pytest.fail(f"{n} Dask workers did not register: {self._logs()}")
                time.sleep(0.2)

    def stop(self) -> None:
        """The workers first (a worker stopped after its scheduler waits for it to answer),
        then the scheduler; SIGKILL for whatever has not exited 10 s after SIGTERM."""
        scheduler, workers = self.processes[:1], self.processes[1:]
        for group in (workers, scheduler):
            for process in group:
                if process.poll() is None:
                    os.killpg(process.pid, signal.SIGTERM)
            for process in group:
                try:
                    process.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    os.killpg(process.pid, signal.SIGKILL)
                    process.wait(timeout=10)


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    c = LoopbackCluster(tmp_path_factory.mktemp("dask"))
    try:
        c.start_scheduler()
        c.start_worker("worker-a")
        c.start_worker("worker-b")
        c.wait_for_workers(2)
        yield c
    finally:
        c.stop()


def test_a_sweep_on_the_cluster_writes_what_the_local_run_writes(cluster, tmp_path):
    sweep_file = tmp_path / "s.toml"
    sweep_file.write_text(
        "seeds = 3\nseed0 = 2\n[overrides]\nduration = 4\n[grid]\ngains.k_p = [0.2, 0.4]\n"
    )
    local, remote = tmp_path / "local", tmp_path / "remote"
    common = ["sweep", str(sweep_file), "--chunk", "2", "--no-plot"]
    assert main([*common, "--workers", "2", "--out", str(local)]) == 0
    assert main([*common, "--cluster", cluster.address, "--out", str(remote)]) == 0
    for name in ("runs.csv", "summary.csv"):
        assert (remote / name).read_bytes() == (local / name).read_bytes(), name
    assert "Dask cluster" in (remote / "sweep.json").read_text()


def test_chunks_of_a_lost_worker_are_run_again_elsewhere(cluster):
    """A third worker is killed (SIGKILL) while it runs a chunk; its chunks are rescheduled
    and every result equals the local one."""
    from distributed import Client

    doomed = cluster.start_worker("worker-doomed")
    cluster.wait_for_workers(3)
    base = to_dict(preset("paper").params)
    params = [validate({**base, "duration": 3.0, "seed": s}) for s in range(12)]
    killed_busy = []

    with Client(cluster.address, set_as_default=False) as observer:

        def kill_when_busy(done: int, total: int) -> None:
            if doomed.poll() is not None:
                return
            names = {a: w["name"] for a, w in observer.scheduler_info()["workers"].items()}
            busy = [a for a, keys in observer.processing().items() if keys]
            if any(names.get(a) == "worker-doomed" for a in busy):
                os.killpg(doomed.pid, signal.SIGKILL)
                killed_busy.append(done)

        remote = evaluate(params, cluster=cluster.address, chunk=1, progress=kill_when_busy)
    assert killed_busy and killed_busy[0] < len(params), "the worker was never killed mid-chunk"
    local = evaluate(params, workers=2, chunk=1)  # the same batches: the same bits
    assert repr(remote) == repr(local)  # repr: nan equals nan
    assert all(isinstance(r, dict) for r in remote)


def test_an_unreachable_scheduler_is_a_clear_error(capsys, tmp_path, monkeypatch):
    monkeypatch.setattr(sweep, "CONNECT_TIMEOUT_S", 2)
    address = f"tcp://127.0.0.1:{_free_port()}"
    argv = ["sweep", "--scenario", "paper", "--runs", "1", "--duration", "1", "--cluster"]
    assert main([*argv, address, "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert f"cannot reach the Dask scheduler at {address}" in err and "Traceback" not in err
    assert not (tmp_path / "out" / "runs.csv").exists()


def test_evaluate_on_a_client_the_caller_keeps_open(cluster):
    from distributed import Client

    base = to_dict(preset("paper").params)
    params = [validate({**base, "duration": 2.0, "seed": s}) for s in range(4)]
    local = evaluate(params, workers=2, chunk=2)
    with Client(cluster.address, set_as_default=False) as client:
        for _ in range(2):  # one connection for many calls (as a tuner would)
            assert repr(evaluate(params, cluster=client, chunk=2)) == repr(local)
        assert client.status == "running"


def test_a_scheduler_without_workers_is_a_clear_error(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(sweep, "WORKERS_TIMEOUT_S", 1)
    empty = LoopbackCluster(tmp_path)
    try:
        empty.start_scheduler()
        argv = ["sweep", "--scenario", "paper", "--runs", "1", "--duration", "1", "--cluster"]
        assert main([*argv, empty.address, "--out", str(tmp_path / "out")]) == 2
    finally:
        empty.stop()
    assert f"no Dask worker joined {empty.address}" in capsys.readouterr().err
