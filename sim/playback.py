"""A recording read back for replay: this project's `run.mcap` (`sim.recording`) or
`run.csv` (`sim.log`), as the `RunRecord` it was written from.

From an MCAP file: the log from the /signals/<group> channels (every run.csv column), the
params from the params.json attachment and their changes from /params (a recording made
before /params existed has none: its params.json holds for every row), the USBL fixes from
/scene/fixes (the newest sphere of each update is the fix delivered then) and the events
from /log. A run.csv
holds the log only: its events are the mode changes in it, drawn with `params`.

Anything else (another format, other channels or columns, a cut-off file) raises
`RecordingError` saying what is wrong.
"""

from __future__ import annotations

import io
import json
import math

import numpy as np
from google.protobuf.message import DecodeError
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from sim.config import ConfigError, validate
from sim.log import COLUMNS, INDEX, MAX_LOG_ROWS, UNITS, Log
from sim.params import SimParams
from sim.recording import GROUPS, PARAMS_TOPIC, RunEvent, RunRecord, mode_events

MCAP_MAGIC = b"\x89MCAP0\r\n"
SIGNAL_TOPICS = {f"/signals/{group}": group for group in GROUPS}
FIXES_TOPIC, EVENTS_TOPIC = "/scene/fixes", "/log"
CSV_HEADER = ",".join(f"{c} [{u}]" for c, u in zip(COLUMNS, UNITS, strict=True))
MAX_UNPACKED_BYTES = 2**30  # an hour's run.mcap unpacks to far less
# What a damaged MCAP file raises from the reader, its decompressors and the decoders.
READ_ERRORS = (McapError, DecodeError, EOFError, OSError, ValueError, KeyError, IndexError,
               TypeError, MemoryError)  # fmt: skip


class RecordingError(ValueError):
    """Why a file is not a recording this console can replay."""


def read_recording(data: bytes, name: str, params: SimParams) -> RunRecord:
    """The run in `data`: an MCAP file (by its magic bytes) or a run.csv (drawn with
    `params`, which a CSV does not hold)."""
    if data.startswith(MCAP_MAGIC):
        return read_mcap(data, name)
    if data.startswith(b"t [s],"):
        return read_run_csv(data, name, params)
    raise RecordingError(
        f"{name} is neither an MCAP recording (run.mcap) nor a run.csv of auv-sim run"
    )


# -- MCAP -----------------------------------------------------------------------------------


def read_mcap(data: bytes, name: str) -> RunRecord:
    try:
        return _read_mcap(make_reader(io.BytesIO(data)), name)
    except READ_ERRORS as error:
        if isinstance(error, RecordingError):
            raise
        raise RecordingError(
            f"{name} is not a complete MCAP file ({type(error).__name__}: {error})"
        ) from None


def _read_mcap(reader, name: str) -> RunRecord:
    summary = reader.get_summary()
    if summary is None or summary.statistics is None:
        raise RecordingError(f"{name} has no MCAP summary: the file is cut off")
    channels = {channel.topic: channel.id for channel in summary.channels.values()}
    missing = sorted(set(SIGNAL_TOPICS) - set(channels))
    if missing:
        raise RecordingError(
            f"{name} is not a recording of this project: no channel {', '.join(missing)}"
        )
    unpacked = sum(index.uncompressed_size for index in summary.chunk_indexes)
    if unpacked > MAX_UNPACKED_BYTES:  # before a decompressor allocates what a chunk claims
        raise RecordingError(
            f"{name}: its chunks claim {unpacked / 2**20:.0f} MiB uncompressed; at most "
            f"{MAX_UNPACKED_BYTES // 2**20} MiB"
        )
    params = _mcap_params(reader, name)
    counts = summary.statistics.channel_message_counts
    rows = {group: counts.get(channels[topic], 0) for topic, group in SIGNAL_TOPICS.items()}
    if len(set(rows.values())) != 1 or not rows["vehicle"]:
        shown = ", ".join(f"{group} {n}" for group, n in rows.items())
        raise RecordingError(f"{name}: the signal channels hold unequal or no rows ({shown})")
    if rows["vehicle"] > MAX_LOG_ROWS:  # the summary's claim, before allocating for it
        raise RecordingError(
            f"{name}: its summary claims {rows['vehicle']} rows; a run of auv-sim logs at "
            f"most {MAX_LOG_ROWS}"
        )
    signals = _Signals(rows["vehicle"], name)
    fixes: list[tuple[float, np.ndarray]] = []
    events: list[RunEvent] = []
    changes: list[tuple[float, SimParams]] = []
    protobuf = DecoderFactory()
    topics = [*SIGNAL_TOPICS, FIXES_TOPIC, EVENTS_TOPIC, PARAMS_TOPIC]
    for schema, channel, message in reader.iter_messages(topics=topics):
        if channel.topic in SIGNAL_TOPICS:
            signals.add(SIGNAL_TOPICS[channel.topic], message.data)
            continue
        if channel.topic == PARAMS_TOPIC:
            changes.append(_params_change(message.data, name))
            continue
        decoded = protobuf.decoder_for(channel.message_encoding, schema)(message.data)
        t = message.log_time / 1e9
        if channel.topic == EVENTS_TOPIC:
            events.append(RunEvent(t, decoded.name, decoded.message))
        elif decoded.entities and decoded.entities[0].spheres:
            p = decoded.entities[0].spheres[-1].pose.position
            fixes.append((t, np.array([p.x, p.y, p.z])))
    log = _checked_log(signals.data, name)
    events.sort(key=lambda e: e.t)
    changes.sort(key=lambda change: change[0])
    return RunRecord(log, params, name, fixes, events, param_changes=changes)


def _params_change(data: bytes, name: str) -> tuple[float, SimParams]:
    """(t, params) of one /params message."""
    message = json.loads(data)
    t = float(message["t"])
    try:
        return t, validate(message["params"], f"{name}: /params at t = {t:g} s")
    except ConfigError as error:
        raise RecordingError(f"{name}: /params at t = {t:g} s is not valid: {error}") from None


def _mcap_params(reader, name: str) -> SimParams:
    attachments = {a.name: a.data for a in reader.iter_attachments()}
    if "params.json" not in attachments:
        raise RecordingError(f"{name} is not a recording of this project: no params.json")
    try:
        return validate(json.loads(attachments["params.json"]), f"{name}: params.json")
    except (ConfigError, json.JSONDecodeError) as error:
        raise RecordingError(f"{name}: params.json is not valid: {error}") from None


class _Signals:
    """The log's rows filled in place from the /signals/<group> messages (JSON), each
    group's messages in log-time order: row k of every group is the same sample."""

    def __init__(self, rows: int, name: str) -> None:
        self.data = np.full((rows, len(COLUMNS)), np.nan)
        self.name = name
        self.next_row = dict.fromkeys(GROUPS, 0)
        self.where = {group: [INDEX["t"], *(INDEX[n] for n in GROUPS[group])] for group in GROUPS}

    def add(self, group: str, payload: bytes) -> None:
        message = json.loads(payload)
        try:
            values = [message["t"], *(_number(message[n]) for n in GROUPS[group])]
        except KeyError as error:
            raise RecordingError(f"{self.name}: /signals/{group} has no field {error}") from None
        row = self.next_row[group]
        self.data[row, self.where[group]] = values
        self.next_row[group] = row + 1


def _number(value: object) -> float:
    return math.nan if value is None else float(value)


def _checked_log(data: np.ndarray, name: str) -> Log:
    t = data[:, INDEX["t"]]
    if not np.all(np.isfinite(t)) or np.any(np.diff(t) < 0):
        raise RecordingError(f"{name}: the times t are not finite and ascending")
    return Log(data, max(len(data), 1), len(data))


# -- run.csv --------------------------------------------------------------------------------


def read_run_csv(data: bytes, name: str, params: SimParams) -> RunRecord:
    text = data.decode("utf-8", errors="replace")
    header, _, body = text.partition("\n")
    if header.strip() != CSV_HEADER:
        raise RecordingError(_header_problem(header.strip().split(","), name))
    lines = body.splitlines()
    table = np.empty((len(lines), len(COLUMNS)))
    for i, line in enumerate(lines):
        values = line.split(",")
        if len(values) != len(COLUMNS):
            raise RecordingError(
                f"{name}: line {i + 2} has {len(values)} values, not {len(COLUMNS)} "
                "(the file is cut off or edited)"
            )
        try:
            table[i] = [float(v) for v in values]
        except ValueError:
            raise RecordingError(f"{name}: line {i + 2} holds a value that is no number") from None
    if not len(table):
        raise RecordingError(f"{name} holds a header but no rows")
    log = _checked_log(table, name)
    return RunRecord(log, params, name, (), mode_events(log))


def _header_problem(columns: list[str], name: str) -> str:
    expected = CSV_HEADER.split(",")
    missing = [c for c in expected if c not in columns]
    extra = [c for c in columns if c not in expected]
    if not missing and not extra:
        return f"{name}: the columns are those of run.csv but in another order"
    parts = [f"missing {', '.join(missing[:5])}{' …' * (len(missing) > 5)}"] if missing else []
    parts += [f"unexpected {', '.join(extra[:5])}{' …' * (len(extra) > 5)}"] if extra else []
    return f"{name} is not a run.csv of this project: columns {'; '.join(parts)}"
