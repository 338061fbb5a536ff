"""The console as the benchmarks run it: in this process, or as `auv-console --workers N`.

`InProcess` is one ConsoleServer in this process with no front (the layout before
workers); `Workers` is the front on a thread of this process and N worker processes
(console.workers.WorkerPool), as the command runs them. Both answer the same questions:
CPU seconds so far (summed over every process), each session's sim time, resident memory
(summed, MB), the sessions per worker, and the slots and waiting places held.
"""

from __future__ import annotations

import argparse
import asyncio
import subprocess
import sys
import threading
import time
from pathlib import Path


def add_workers_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--workers",
        type=int,
        default=2,
        help="worker processes behind the front, as auv-console --workers (0: one "
        "ConsoleServer in this process, no front)",
    )


def clients_ready(script: str, *args: str) -> subprocess.Popen:
    """`python script --client ARGS` (a process of raw websocket clients), once it has
    printed READY: its clients are connected."""
    child = subprocess.Popen(
        [sys.executable, script, "--client", *args], stdout=subprocess.PIPE, text=True
    )
    assert child.stdout is not None
    for line in child.stdout:
        if line.startswith("READY"):
            break
    return child


def rss_mb(pid: int | str = "self") -> float:
    """Resident memory of a process (this one by default), MB (Linux)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


class InProcess:
    """One ConsoleServer in this process, no front (`--workers 0`: the old layout)."""

    def __init__(self, max_sessions: int) -> None:
        from console.app import DEFAULT_SCENARIO
        from console.server import ConsoleOptions, ConsoleServer
        from sim.config import preset

        self.server = ConsoleServer(
            ConsoleOptions(preset(DEFAULT_SCENARIO), port=0, max_sessions=max_sessions)
        )
        self.port = self.server.port

    def snapshot(self) -> tuple[float, dict]:
        """(CPU seconds so far, sim time of every session)."""
        return time.process_time(), {sid: s.state.t for sid, s in self.server.sessions().items()}

    def front_cpu_s(self) -> float:
        """No front: 0."""
        return 0.0

    def rss_mb(self) -> float:
        return rss_mb()

    def per_worker(self) -> list[int]:
        return [len(self.server.sessions())]

    def held(self) -> tuple[int, int]:
        """(slots held: sessions and sessions being built, places in the waiting line)."""
        waiting = len(self.server.waiting())
        return self.server.clients_held() - waiting, waiting

    def stop(self) -> None:
        self.server.stop()


class Workers:
    """`auv-console --workers N` as the command runs it: the front on a thread of this
    process, N worker processes; CPU and memory are summed over all of them."""

    def __init__(self, max_sessions: int, workers: int) -> None:
        from console.access import Access
        from console.app import DEFAULT_SCENARIO
        from console.front import Front
        from console.server import ConsoleOptions
        from console.workers import WorkerPool
        from sim.config import preset

        self.pool = WorkerPool(
            ConsoleOptions(preset(DEFAULT_SCENARIO), max_sessions=max_sessions), workers
        )
        self.front = Front(self.pool, Access(), "127.0.0.1", 0)
        self.loop = asyncio.new_event_loop()
        threading.Thread(target=self.loop.run_forever, daemon=True).start()
        self.port = asyncio.run_coroutine_threadsafe(self.front.start(), self.loop).result(30)

    def snapshot(self) -> tuple[float, dict]:
        """(CPU seconds so far over the front and the workers, sim time of every session)."""
        stats = self.pool.stats()
        cpu = time.process_time() + sum(w["cpu_s"] for w in stats)
        return cpu, {(i, sid): t for i, w in enumerate(stats) for sid, t in w["sim_t"].items()}

    def front_cpu_s(self) -> float:
        """CPU seconds so far of this process: the front (the benchmark's own main thread
        mostly sleeps)."""
        return time.process_time()

    def rss_mb(self) -> float:
        return rss_mb() + sum(rss_mb(w.process.pid) for w in self.pool.workers)

    def per_worker(self) -> list[int]:
        return [len(w["sim_t"]) for w in self.pool.stats()]

    def held(self) -> tuple[int, int]:
        """(slots held over every worker, places in the shared waiting line)."""
        admission = self.pool.admission
        return sum(admission.sessions), admission.waiting()

    def stop(self) -> None:
        asyncio.run_coroutine_threadsafe(self.front.close(), self.loop).result(10)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.pool.stop()


def start(max_sessions: int, workers: int) -> InProcess | Workers:
    """`workers` worker processes behind the front, or (0) one server in this process."""
    return Workers(max_sessions, workers) if workers else InProcess(max_sessions)
