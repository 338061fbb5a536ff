"""Replay tab: the timeline of this session (or of an opened recording) and its controls.

Moving the slider, playing, stepping or jumping to an event shows that moment in the 3D
scene, the status and the plots (`console.timeline`); the live simulation pauses unless
"Keep the simulation running" is ticked. "Open recording" takes a run.mcap or run.csv of at
most RECORDING_MAX_BYTES through the console's upload gate; a file that is not one is
answered with what is wrong and changes nothing.
"""

from __future__ import annotations

import html
import logging
import math
import threading

import viser
from viser import UploadedFile

from console.apart import ChildLostError, run_apart
from console.controls import show_chosen
from console.inbound import MAX_UPLOAD_BYTES, accept_uploads
from console.session import Session
from console.tabs import Tab, TabContext
from console.timeline import RATES, History, Timeline
from sim.playback import RecordingError, read_recording
from sim.recording import RunRecord

log = logging.getLogger(__name__)
# One recording parsed at a time in this process: every upload held at once is a copy of
# up to RECORDING_MAX_BYTES, and each parse a child process of up to about twice that.
_OPENING = threading.Lock()

RECORDING_MAX_BYTES = MAX_UPLOAD_BYTES  # the upload gate's most: over an hour of run.mcap
RECORDING_FORMATS = (".mcap", ".csv")
RATE_LABELS = {"½": 0.5, "1": 1.0, "2": 2.0, "5": 5.0, "10": 10.0}
MOVES = ("◀ event", "◀ step", "Play", "step ▶", "event ▶")
PLAYING_MOVES = ("◀ event", "◀ step", "Pause", "step ▶", "event ▶")
MIN_SPAN_S = 0.1  # the slider's range before anything is logged
assert tuple(RATE_LABELS.values()) == RATES


class ReplayTab(Tab):
    title = "Replay"
    icon = viser.Icon.HISTORY

    def __init__(self, context: TabContext) -> None:
        super().__init__(context)
        gui, controls = self.gui, self.controls
        self.timeline: Timeline = context.actions.timeline
        with gui.add_folder("Timeline"):
            self.source = gui.add_html("")
            self.slider = gui.add_slider(
                "t [s]",
                0.0,
                MIN_SPAN_S,
                0.1,
                MIN_SPAN_S,
                hint="Show the run at this sim time: scene, status and plots",
            )
            controls.on_update(self.slider, self._on_slider)
            self._sent_t = MIN_SPAN_S  # the value last put on the slider
            self.moves = gui.add_button_group(
                "Go",
                MOVES,
                hint="Previous event, one log row back, play or pause, one row "
                "on, next event (mode change, gesture, alarm)",
            )
            moves = controls.choice(self.moves, (*MOVES, "Pause"), self._on_move)
            controls.on_click(self.moves, moves)
            self.rates = gui.add_button_group(
                "Playback ×1", tuple(RATE_LABELS), hint="Sim seconds per wall second"
            )
            rates = controls.choice(self.rates, tuple(RATE_LABELS), self._on_rate)
            controls.on_click(self.rates, rates)
            self.keep_running = gui.add_checkbox(
                "Keep the simulation running",
                False,
                hint="Replay while the live simulation runs on (the slider's end follows it)",
            )
            controls.on_update(self.keep_running, self._on_keep_running)
            self.live_button = gui.add_button(
                "Back to live",
                icon=viser.Icon.PLAYER_TRACK_NEXT,
                hint="The live view again (resumes the simulation if the replay paused it)",
            )
            back = lambda: self.timeline.request(Timeline.back_to_live)  # noqa: E731
            controls.on_click(self.live_button, back)
        with gui.add_folder("Open recording"):
            upload = gui.add_upload_button(
                "Open recording",
                icon=viser.Icon.UPLOAD,
                mime_type=",".join(RECORDING_FORMATS),
                hint=f"A run.mcap or run.csv of this project (at most "
                f"{RECORDING_MAX_BYTES // 2**20} MB), replayed here; the live simulation pauses",
            )
            accept_uploads(upload, max_bytes=RECORDING_MAX_BYTES)
            self.upload = upload
            # read outside the panel's lock: parsing a large recording takes seconds
            upload.on_upload(lambda event: self._on_upload(event.target.value))
            self.open_result = gui.add_html(
                _note(f"run.mcap or run.csv, at most {RECORDING_MAX_BYTES // 2**20} MB.", None)
            )

    # -- callbacks (viser's threads, under the panel's lock) ----------------------------

    def _on_slider(self) -> None:
        value = self.slider.value
        if isinstance(value, int | float) and math.isfinite(value):
            self.timeline.request(lambda timeline: timeline.scrub(float(value)))

    def _on_move(self, move: str) -> None:
        actions = {
            "◀ event": lambda timeline: timeline.jump(-1),
            "◀ step": lambda timeline: timeline.step(-1),
            "Play": lambda timeline: timeline.play(True),
            "Pause": lambda timeline: timeline.play(False),
            "step ▶": lambda timeline: timeline.step(1),
            "event ▶": lambda timeline: timeline.jump(1),
        }
        self.timeline.request(actions[move])

    def _on_rate(self, label: str) -> None:
        self.timeline.request(lambda timeline: timeline.set_rate(RATE_LABELS[label]))

    def _on_keep_running(self) -> None:
        keep = self.keep_running.value is True
        self.timeline.request(lambda timeline: timeline.set_keep_running(keep))

    def _on_upload(self, file: object) -> None:
        """Read the file here (a viser thread, not the loop), then hand it to the view."""
        name = str(getattr(file, "name", ""))
        content = getattr(file, "content", b"")
        if self.upload._impl.value is file:  # viser keeps the upload (up to 64 MiB) as the
            self.upload._impl.value = UploadedFile("", b"")  # button's value: drop it
        record = self._read(name, content)
        if isinstance(record, str):
            self.open_result.content = _note(f"{record}. Nothing changed.", False)
            return
        shown = html.escape(name)
        history = History(
            record.log, record.params, record.fixes, record.events, name, record.param_changes
        )
        self.timeline.request(lambda timeline: timeline.open(history))
        first, last = history.span
        self.open_result.content = _note(
            f"Opened {shown}: {history.log.n} rows, t = {first:.1f}-{last:.1f} s, "
            f"{len(history.events)} events. Back to live returns to this session.",
            True,
        )

    def _read(self, name: str, content: object) -> RunRecord | str:
        """The recording in `content`, or why there is none (HTML-escaped)."""
        shown = html.escape(name)
        if not isinstance(content, bytes):
            return f"{shown}: no file content arrived"
        if not _OPENING.acquire(blocking=False):
            return f"{shown}: another recording is being opened on this server; try again soon"
        try:  # in a child process: the parse holds an interpreter for seconds
            return run_apart(read_recording, content, name, self.controls.params())
        except RecordingError as error:
            return html.escape(str(error))
        except ChildLostError as error:
            return f"{shown}: {error}"
        except Exception as error:  # a decoder's own error class: the tab still says why
            log.warning("Open recording %.80r: %s", name, type(error).__name__)
            return f"{shown} could not be read ({type(error).__name__})"
        finally:
            _OPENING.release()

    # -- showing (loop thread) ----------------------------------------------------------

    def refresh(self, session: Session) -> None:
        replay = self.timeline.replay
        history = replay.history if replay else self.timeline.live_history()
        first, last = history.span
        if replay is None:  # live: move the slider's end once a sim second, not every tick
            last = float(math.floor(last))
        t = replay.t if replay else last
        top = max(last, first + MIN_SPAN_S)
        if self.slider.min != first or self.slider.max != top:
            self.slider.min, self.slider.max = first, top
        self._show_t(t)
        show_chosen(self.rates, "Playback", RATE_LABELS, self.timeline.rate)
        moves = PLAYING_MOVES if replay and replay.playing else MOVES
        if self.moves.options != moves:
            self.moves.options = moves
        what = "live: this session" if replay is None else f"replaying {history.name}"
        source = f"<b>{html.escape(what)}</b>, {first:.1f}-{last:.1f} s"
        if self.timeline.note:
            source += f"<br><span style='color:#ffb000'>{html.escape(self.timeline.note)}</span>"
        if self.source.content != (text := _note(source, None)):
            self.source.content = text

    def _show_t(self, t: float) -> None:
        """Put the slider at `t` unless it was put there last. A value this sends may reach
        the browser after the operator moved the slider (whose move set the server's value
        to what the replay then shows): so `t` is sent again even if viser, holding the
        operator's value, would skip it as unchanged."""
        if t == self._sent_t:
            return
        if self.slider.value == t:
            self.slider._impl.value = math.nan  # viser sends only a value that changed
        self.controls.put_back(self.slider, t)
        self._sent_t = t


def _note(text: str, ok: bool | None) -> str:
    color = {True: "#2fbf71", False: "#ff4d4f", None: "#3a4650"}[ok]
    return (
        "<div style='font-family:Inter,Helvetica,sans-serif;font-size:12px;padding:6px 8px;"
        f"border-radius:6px;border:1px solid {color};background:{color}1f;color:#e8edf1'>"
        f"{text}</div>"
    )
