"""Worker processes: each runs a ConsoleServer (viser on a loopback port of its own) and
its sessions; the front (console/front.py) hands every tab to one of them.

`Admission` is the session cap and the waiting line shared by all workers, in shared
memory: a slot freed in one worker goes to the tab that has waited longest in any worker
(the session is then built where that tab is connected). `WorkerPool` starts the workers,
learns their ports, and replaces a worker that dies; only that worker's sessions are lost.
"""

from __future__ import annotations

import atexit
import contextlib
import enum
import hmac
import io
import math
import multiprocessing
import secrets
import signal
import sys
import threading
import time
from dataclasses import dataclass, replace
from multiprocessing.connection import Connection

MP = multiprocessing.get_context("spawn")
LINE_SLOTS = 4096  # tickets of tabs waiting in line, over all workers
READY_TIMEOUT_S = 120.0
FRONT_HEADER = "X-Auv-Front"  # the front's secret, on every connection it hands a worker
POLICY_VIOLATION = 1008
STATS = "stats"
PUBLISH_S = 1.0  # how often a worker publishes its sessions' real-time factor


class Admission:
    """The session cap and the waiting line over every worker (process-safe).

    A newcomer `arrive`s: it gets a slot at once (None) when one is free and nobody waits,
    else a ticket (0 if `max_waiting` tabs already wait). A worker asks `admit(ticket)`
    for its longest waiter; it succeeds when a slot is free and no ticket anywhere is
    older. `release` frees a slot, `leave` drops a waiter's ticket. `sessions[i]` counts
    worker i's sessions (the front reads it).
    """

    def __init__(self, max_sessions: int, workers: int = 1, max_waiting: int = LINE_SLOTS) -> None:
        if not 0 <= max_waiting <= LINE_SLOTS:
            raise ValueError(f"max_waiting {max_waiting} is outside 0..{LINE_SLOTS}")
        self.max_sessions, self.max_waiting = max_sessions, max_waiting
        self._lock = MP.Lock()
        self._free = MP.Value("q", max_sessions, lock=False)
        self._next_ticket = MP.Value("q", 1, lock=False)
        self._tickets = MP.Array("q", LINE_SLOTS, lock=False)  # 0 = no one
        self._owners = MP.Array("i", LINE_SLOTS, lock=False)  # the worker of each ticket
        self.sessions = MP.Array("i", workers, lock=False)
        # the lowest real-time factor of each worker's sessions (NaN: none), for /healthz
        self.rtf_min = MP.Array("d", [math.nan] * workers, lock=False)

    @classmethod
    def for_options(cls, options, workers: int = 1) -> Admission:
        """The admission of ConsoleOptions' cap and waiting line over `workers` workers."""
        return cls(options.max_sessions, workers, options.max_waiting)

    def arrive(self, worker: int) -> int | None:
        with self._lock:
            tickets = list(self._tickets)
            waiting = LINE_SLOTS - tickets.count(0)
            if self._free.value > 0 and not waiting:
                self._take(worker)
                return None
            if waiting >= self.max_waiting:
                return 0
            ticket = self._next_ticket.value
            self._next_ticket.value += 1
            index = tickets.index(0)
            self._tickets[index], self._owners[index] = ticket, worker
            return ticket

    def admit(self, ticket: int, worker: int) -> bool:
        with self._lock:
            waiting = [t for t in self._tickets if t]
            if self._free.value <= 0 or ticket not in waiting or min(waiting) != ticket:
                return False
            self._drop(ticket)
            self._take(worker)
            return True

    def leave(self, ticket: int) -> None:
        with self._lock:
            self._drop(ticket)

    def release(self, worker: int) -> None:
        with self._lock:
            self._free.value += 1
            self.sessions[worker] -= 1

    def place(self, ticket: int) -> int:
        """1 for the longest waiter over all workers."""
        with self._lock:
            return 1 + sum(1 for t in self._tickets if 0 < t < ticket)

    def waiting(self) -> int:
        with self._lock:
            return sum(1 for t in self._tickets if t)

    def forget_worker(self, worker: int) -> None:
        """A worker died: give back its slots and drop its waiters."""
        with self._lock:
            self._free.value += self.sessions[worker]
            self.sessions[worker] = 0
            for i, owner in enumerate(self._owners):
                if owner == worker:
                    self._tickets[i] = 0

    def _take(self, worker: int) -> None:
        self._free.value -= 1
        self.sessions[worker] += 1

    def _drop(self, ticket: int) -> None:
        for i, t in enumerate(self._tickets):
            if t == ticket:
                self._tickets[i] = 0


@dataclass(frozen=True)
class WorkerSeat:
    """What a ConsoleServer in a worker needs to take part in the shared admission, and
    the secret by which the front vouches for each connection it hands over."""

    admission: Admission
    index: int
    front_secret: str = ""

    async def refuse_bypass(self, live) -> None:
        """Close `live` (a websockets connection to this worker's loopback port) unless the
        front vouched for it: a tab that bypassed the front also bypassed its token check.
        Run before viser sends the tab anything."""
        if live is None:
            return
        vouched = live.request.headers.get(FRONT_HEADER, "")
        if not hmac.compare_digest(vouched.encode(), self.front_secret.encode()):
            await live.close(POLICY_VIOLATION, "connect through the console's address")


def _worker_main(options, seat: WorkerSeat, pipe: Connection) -> None:
    """A worker process: serve on a loopback port, report it, run until the front goes."""
    from console.evaluation import stop_shared_evaluator
    from console.server import ConsoleServer

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the front, which stops us
    with contextlib.redirect_stdout(io.StringIO()):  # viser's banner names the loopback
        server = ConsoleServer(replace(options, host="127.0.0.1", port=0, seat=seat))
    pipe.send(server.port)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    watcher = threading.Thread(target=_answer, args=(server, pipe, stop), daemon=True)
    watcher.start()
    while not stop.wait(PUBLISH_S):
        rtfs = [s.rtf for s in server.sessions().values() if math.isfinite(s.rtf)]
        seat.admission.rtf_min[seat.index] = min(rtfs, default=math.nan)
    server.stop()
    stop_shared_evaluator()
    sys.exit(0)


def _answer(server, pipe: Connection, stop: threading.Event) -> None:
    """Answer the front's `stats` requests until the pipe closes (the front is gone)."""
    with contextlib.suppress(EOFError, OSError):
        while pipe.recv() == STATS:
            sessions = server.sessions()
            pipe.send(
                {"cpu_s": time.process_time(), "sim_t": {k: s.state.t for k, s in sessions.items()}}
            )
    stop.set()


@dataclass
class Worker:
    index: int
    process: multiprocessing.process.BaseProcess
    pipe: Connection
    port: int
    generation: int  # how many times this seat has been (re)started


class WorkerPool:
    """N worker processes; `replace_dead()` restarts any that died."""

    def __init__(self, options, count: int) -> None:
        self.options = options
        self.admission = Admission.for_options(options, count)
        self.front_secret = secrets.token_urlsafe(24)
        self.workers: list[Worker] = [self._start(i, 0) for i in range(count)]
        # Before multiprocessing's own exit handler, which would wait for the (non-daemonic)
        # workers: they stop when told or when their pipe closes, and it holds the pipes.
        atexit.register(self.stop)
        for worker in self.workers:
            worker.port = self._wait_ready(worker)

    def _start(self, index: int, generation: int) -> Worker:
        ours, theirs = MP.Pipe()
        seat = WorkerSeat(self.admission, index, self.front_secret)
        process = MP.Process(  # not daemonic: Python refuses a daemonic process children,
            target=_worker_main,  # and a worker starts the Tuning tab's evaluation process
            args=(self.options, seat, theirs),
            name=f"auv-console-worker-{index}",
        )
        process.start()
        theirs.close()
        return Worker(index, process, ours, 0, generation)

    def _wait_ready(self, worker: Worker) -> int:
        if not worker.pipe.poll(READY_TIMEOUT_S):
            raise RuntimeError(f"worker {worker.index} did not start in {READY_TIMEOUT_S:g} s")
        try:
            return int(worker.pipe.recv())
        except EOFError:
            raise RuntimeError(
                f"worker {worker.index} exited while starting (code "
                f"{worker.process.join(5) or worker.process.exitcode})"
            ) from None

    def dead(self) -> list[Worker]:
        return [w for w in self.workers if not w.process.is_alive()]

    def replace(self, worker: Worker) -> Worker:
        """Start a fresh process in a dead worker's seat (blocking until it serves)."""
        worker.process.join(1)
        worker.pipe.close()
        self.admission.forget_worker(worker.index)
        fresh = self._start(worker.index, worker.generation + 1)
        fresh.port = self._wait_ready(fresh)
        self.workers[worker.index] = fresh
        return fresh

    def least_loaded(self, open_connections: list[int]) -> Worker:
        """The live worker with the fewest sessions (then the fewest open connections)."""
        live = [w for w in self.workers if w.process.is_alive() and w.port]
        if not live:
            raise RuntimeError("no worker is running")
        sessions = self.admission.sessions
        return min(live, key=lambda w: (sessions[w.index], open_connections[w.index], w.index))

    def stats(self) -> list[dict]:
        """Each worker's process CPU seconds and its sessions' sim times (for benchmarks)."""
        answers = []
        for worker in self.workers:
            worker.pipe.send(STATS)
            answers.append(worker.pipe.recv())
        return answers

    def stop(self) -> None:
        for worker in self.workers:
            if worker.process.is_alive():
                worker.process.terminate()
        deadline = time.monotonic() + 10
        for worker in self.workers:
            worker.process.join(max(deadline - time.monotonic(), 0.1))
            if worker.process.is_alive():
                worker.process.kill()
            worker.pipe.close()


class Place(enum.Enum):
    SESSION = "a session now"
    LINE = "a place in the waiting line"
    NONE = "nothing: the sessions and the waiting line are full"


class SharedLine:
    """A ConsoleServer's view of the admission: which of its clients hold a slot or a
    ticket (call under the server's lock)."""

    def __init__(self, seat: WorkerSeat) -> None:
        self.seat = seat
        self._tickets: dict[int, int] = {}  # waiting client id -> ticket
        self._admitted: set[int] = set()

    def arrive(self, cid: int) -> Place:
        ticket = self.seat.admission.arrive(self.seat.index)
        if ticket is None:
            self._admitted.add(cid)
            return Place.SESSION
        if not ticket:
            return Place.NONE
        self._tickets[cid] = ticket
        return Place.LINE

    def admit(self, cid: int) -> bool:
        """Give waiting `cid` a slot if one is free and nobody has waited longer."""
        ticket = self._tickets.get(cid)
        if ticket is None or not self.seat.admission.admit(ticket, self.seat.index):
            return False
        del self._tickets[cid]
        self._admitted.add(cid)
        return True

    def release(self, cid: int) -> None:
        """`cid` left: free its slot or its place in line."""
        if cid in self._admitted:
            self._admitted.discard(cid)
            self.seat.admission.release(self.seat.index)
        elif (ticket := self._tickets.pop(cid, None)) is not None:
            self.seat.admission.leave(ticket)

    def place(self, cid: int) -> int:
        return self.seat.admission.place(self._tickets[cid])
