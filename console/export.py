"""Downloads of a session: its log (CSV), metrics (JSON), event log (CSV), its MCAP
recording for Foxglove or Lichtblick (`sim.recording`), its replay page (HTML,
`console.html_replay`, the last HTML_SPAN_S) and its settings as a scenario
file (TOML, `sim.config.scenario_toml`: `auv-sim validate` and `auv-sim run` take it, and
loading it gives the identical params).

Each file is named `<scenario>-<UTC time>-<kind>`, e.g.
`strong_current-20261218T031500Z-run.csv`, so downloads of several runs never overwrite
each other and sort by time. Exports are built on a thread of their own (never the loop's,
nor viser's callback pool, whose 32 threads a flood of presses used to fill): the session
hands over a copy (`Snapshot`) and that thread formats and sends it, one export at a time.
A client has at most one export in flight (a repeat press is ignored and it is told so),
and none is started while MAX_BACKLOG_BYTES already wait to reach that client: a browser
that never reads makes the server hold at most one export for it.
"""

from __future__ import annotations

import csv
import io
import json
import math
import re
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from datetime import UTC, datetime

import numpy as np
import viser
from viser import _messages as viser_messages

from console.html_replay import html_text
from console.session import Session, SessionSnapshot, Snapshot
from sim.config import scenario_table, scenario_toml
from sim.log import Log
from sim.metrics import metrics
from sim.recording import RunEvent, RunRecord, mcap_bytes

DOWNLOAD_TIMEOUT_S = 10.0
WAIT_SLICE_S = 0.1  # how often a wait for a session's snapshot checks its view is still open
MAX_BACKLOG_BYTES = 8 * 2**20  # bytes waiting to reach a client before an export is held back
MAX_QUEUED = 32  # exports waiting for the export thread, over all clients
# The replay page covers the session's last 10 minutes: building it costs about 0.7 s of
# CPU per simulated minute (bench/bench_recording.py), which the export thread takes from
# the sessions' loop (the GIL); an hour would take some 40 s.
HTML_SPAN_S = 600.0


def _metrics_json(snapshot: SessionSnapshot) -> bytes:
    figures = metrics(snapshot.log, snapshot.params) if snapshot.log.n else {}
    report = {  # the scenario as a scenario file's table: `auv-sim validate` reads this file
        "scenario": scenario_table(snapshot.params, snapshot.scenario_name),
        "metrics": {k: (v if math.isfinite(v) else None) for k, v in figures.items()},
        "events": [{"t": e.t, "kind": e.kind, "text": e.text} for e in snapshot.events],
    }
    return json.dumps(report, indent=2, default=str).encode()


def _events_csv(snapshot: SessionSnapshot) -> bytes:
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(("t [s]", "kind", "event"))
    writer.writerows((f"{e.t:.2f}", e.kind, e.text) for e in snapshot.events)
    return out.getvalue().encode()


def _record(snapshot: SessionSnapshot) -> RunRecord:
    events = [RunEvent(e.t, e.kind, e.text) for e in snapshot.events]
    figures = metrics(snapshot.log, snapshot.params) if snapshot.log.n else None
    return RunRecord(
        snapshot.log, snapshot.params, snapshot.scenario_name, snapshot.fixes, events, figures,
        snapshot.param_changes,
    )  # fmt: skip


def _html(snapshot: SessionSnapshot) -> bytes:
    """The replay page of the session's last HTML_SPAN_S (`auv-sim run --html`'s page)."""
    log = snapshot.log
    start = log.column("t")[-1] - HTML_SPAN_S if log.n else 0.0
    first = int(np.searchsorted(log.column("t"), start))
    recent = Log(log.rows()[first:], log.max_rows, log.n - first)
    fixes = tuple(fix for fix in snapshot.fixes if fix[0] >= start)
    record = RunRecord(
        recent, snapshot.params, snapshot.scenario_name, fixes,
        param_changes=snapshot.param_changes,
    )  # fmt: skip
    return html_text(record).encode()


@dataclass(frozen=True)
class ExportKind:
    suffix: str  # the end of the file name
    render: Callable[[SessionSnapshot], bytes]


KINDS: dict[str, ExportKind] = {
    "csv": ExportKind("run.csv", lambda s: s.log.csv_text().encode()),
    "metrics": ExportKind("metrics.json", _metrics_json),
    "events": ExportKind("events.csv", _events_csv),
    "mcap": ExportKind("run.mcap", lambda s: mcap_bytes(_record(s))),
    "html": ExportKind("run.html", _html),
    "scenario": ExportKind(
        "scenario.toml",
        lambda s: scenario_toml(s.params, s.scenario_name).encode(),
    ),
}


def file_name(scenario: str, suffix: str, when: datetime) -> str:
    """`<scenario>-<UTC time>-<suffix>`, the scenario name made safe for a file name."""
    stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", scenario).strip("._") or "scenario"
    return f"{stem}-{when.astimezone(UTC):%Y%m%dT%H%M%SZ}-{suffix}"


def export(snapshot: SessionSnapshot, kind: str, when: datetime | None = None) -> tuple[str, bytes]:
    """(file name, content) of one kind of download."""
    spec = KINDS[kind]
    name = file_name(snapshot.scenario_name, spec.suffix, when or datetime.now(UTC))
    return name, spec.render(snapshot)


Tell = Callable[[str, str], None]  # (title, text) to the client that asked
Alive = Callable[[], bool]  # whether the session's view is still open (its session advances)


def backlog_bytes(client: viser.ClientHandle) -> int:
    """Bytes queued for `client` and not yet taken by its socket: downloads waiting in
    its viser buffer plus what its connection has not written (private: viser exposes
    neither)."""
    buffer = client._websock_connection._state.message_buffer
    with buffer.buffer_lock:
        waiting = list(buffer.message_from_id.values())
    queued = sum(len(m.content) for m in waiting if isinstance(m, viser_messages.FileTransferPart))
    connection = client._viser_server._websock_server._live_connections.get(client.client_id)
    transport = None if connection is None else connection.transport
    return queued + (0 if transport is None else transport.get_write_buffer_size())


class Exports:
    """The export thread and its bookkeeping (one for the process)."""

    def __init__(self) -> None:
        self._thread = ThreadPoolExecutor(1, thread_name_prefix="console-export")
        self._lock = threading.Lock()
        self._in_flight: set[int] = set()  # id() of the clients (or sessions) served
        self.sent = 0  # counters changed under _lock: viser's pool threads and this one count
        self.refused = 0  # repeats, held back for a backlog, or past MAX_QUEUED

    def request(
        self,
        session: Session,
        kind: str,
        targets: list[viser.ClientHandle],
        tell: Tell,
        alive: Alive,
    ) -> None:
        """Queue one kind of download of `session` for `targets` (one client, or every
        viewer) unless one is in flight for them or they have not taken the last one.
        `alive` says whether the session still advances: a closed view never answers."""
        key = id(targets[0]) if len(targets) == 1 else id(session)
        refusal = self._refusal(key, targets)
        if refusal is not None:
            tell(*refusal)
            return
        self._thread.submit(self._run, key, session, kind, targets, tell, alive)

    def _refusal(self, key: int, targets: list[viser.ClientHandle]) -> tuple[str, str] | None:
        """Why this request is refused (counted), or None once it is in flight."""
        with self._lock:
            refusal = self._why_refused(key, targets)
            if refusal is None:
                self._in_flight.add(key)
            else:
                self.refused += 1
        return refusal

    def _why_refused(self, key: int, targets: list[viser.ClientHandle]) -> tuple[str, str] | None:
        if key in self._in_flight:
            return (
                "Download already under way",
                "Your last download is still being prepared: this press was ignored.",
            )
        if len(self._in_flight) >= MAX_QUEUED:
            return ("Downloads busy", "Many downloads are being prepared: try again soon.")
        if any(backlog_bytes(t) > MAX_BACKLOG_BYTES for t in targets):
            return (
                "Download held back",
                "Your browser has not yet received the last download: try again once it has.",
            )
        return None

    def _run(
        self,
        key: int,
        session: Session,
        kind: str,
        targets: list[viser.ClientHandle],
        tell: Tell,
        alive: Alive,
    ) -> None:
        try:
            snapshot = _snapshot(session, alive)
            if snapshot is None:
                if alive():
                    tell("Download failed", "The session did not answer: try again.")
                return
            name, content = export(snapshot, kind)
            del snapshot
            for target in targets:
                target.send_file_download(name, content, save_immediately=True)
            with self._lock:
                self.sent += 1
        finally:
            with self._lock:
                self._in_flight.discard(key)

    def idle(self) -> bool:
        with self._lock:
            return not self._in_flight


def _snapshot(session: Session, alive: Alive) -> SessionSnapshot | None:
    """The session's snapshot, or None if it did not answer within DOWNLOAD_TIMEOUT_S, its
    queue was full, it failed (logged), or its view closed (a closed tab's session never
    advances: waiting for it would hold the export thread, so every client's downloads)."""
    if not alive():
        return None
    request = Snapshot()
    session.submit(request)
    deadline = time.monotonic() + DOWNLOAD_TIMEOUT_S
    while alive() and time.monotonic() < deadline:
        try:
            return request.reply.result(timeout=WAIT_SLICE_S)
        except TimeoutError:
            continue
        except Exception:  # dropped from a full queue, or failed (logged)
            return None
    return None


EXPORTS = Exports()
