"""The console's timeline: the history lookup, scrubbing a session (live paused, or kept
running), playing, stepping, jumping to events, back to live, and opening recordings."""

import io
import math
import os
import re
import subprocess
import sys

import numpy as np
import pytest
from console_testing import VirtualClock, offline_view
from mcap.reader import make_reader
from mcap.writer import Writer
from viser import UploadedFile

from console import apart
from console.alarms import Alarm
from console.apart import run_apart
from console.inbound import upload_cap
from console.session import ChangeParams, Event
from console.status import alarms_at
from console.tabs import replay_tab
from console.timeline import History, Replay, Timeline
from sim import commands as cmd
from sim.commands import Gesture
from sim.config import preset
from sim.log import COLUMNS, INDEX, Log
from sim.playback import SIGNAL_TOPICS
from sim.recording import RunEvent, RunRecord, mcap_bytes


def synthetic_log(times) -> Log:
    data = np.zeros((len(times), len(COLUMNS)))
    data[:, INDEX["t"]] = times
    data[:, INDEX["x"]] = 10.0 * np.asarray(times)  # x tells the row apart
    return Log(data, len(times), len(times))


EVENTS = [
    Event(2.0, "retask", "gesture stay"),
    Event(3.0, "change", "r_safe 4 m"),  # not a stop of the timeline
    Event(5.0, "alarm", "ALARM too close to the diver: 1.2 m"),
    Event(7.0, "clear", "cleared: too close to the diver"),
]


@pytest.fixture
def history() -> History:
    return History(
        synthetic_log(np.arange(0.0, 10.0, 0.1)), preset("paper").params, [], EVENTS, "x"
    )


def test_a_time_finds_the_last_row_logged_at_or_before_it(history: History) -> None:
    assert history.row_at(3.0) == 30
    assert history.row_at(3.04) == 30  # between rows: the earlier one
    assert history.row_at(3.0999) == 30 and history.row_at(3.1) == 31
    assert history.row_at(-5.0) == 0 and history.row_at(99.0) == 99
    assert history.span == pytest.approx((0.0, 9.9))


def test_events_before_and_after_skip_changes_and_the_moment_itself(history: History) -> None:
    assert history.event_after(0.0) == 2.0
    assert history.event_after(2.0) == 5.0  # strictly after; the change at 3 s is no stop
    assert history.event_before(5.0) == 2.0
    assert history.event_before(2.0) is None and history.event_after(5.0) is None
    replay = Replay(history, 4.0, live=False, paused_live=False)
    assert replay.jump(1) and replay.t == 5.0
    assert not replay.jump(1) and replay.t == 5.0
    assert replay.jump(-1) and replay.t == 2.0


def test_step_moves_one_row_and_play_stops_at_the_end(history: History) -> None:
    replay = Replay(history, 3.0, live=False, paused_live=False, rate=5.0)
    replay.step(1)
    assert replay.t == pytest.approx(3.1)
    replay.step(-2)
    assert replay.t == pytest.approx(2.9)
    replay.playing = True
    replay.play(0.2)  # x5: 1 s of sim time
    assert replay.t == pytest.approx(3.9) and replay.playing
    replay.play(10.0)
    assert replay.t == pytest.approx(9.9) and not replay.playing
    replay.seek(math.nan)  # a slider read while its value is being resent
    assert replay.t == pytest.approx(9.9)


def test_scrubbing_a_session_shows_that_moment_and_pauses_live() -> None:
    clock = VirtualClock()
    with offline_view() as view:
        session = view.session
        clock.run(view, 4.0)
        session.submit(cmd.DiverGesture(Gesture.STAY))
        clock.run(view, 2.0)
        view.timeline.request(lambda timeline: timeline.scrub(1.5))
        clock.run(view, 0.05)
        replay = view.timeline.replay
        assert session.paused and replay.paused_live
        assert "REPLAY t = 1.5 s · live paused at 6.0 s" in view.panel.status.content
        assert ">recorded to<" in view.panel.status.content  # a tile named in full
        row = session.log.data[replay.history.row_at(1.5)]
        assert np.allclose(view.scene.auv.position, row[1:4])
        assert not view.scene.handles["diver"].visible  # no drags into the live run
        view.panel.replay.rates.value = "5"  # as a click on its button
        clock.run(view, 0.3)
        assert view.panel.replay.rates.label == "Playback ×5"  # viser lights no button
        assert "5× · paused" in view.panel.status.content
        view.timeline.request(lambda timeline: timeline.jump(1))  # to the gesture at 4 s
        clock.run(view, 0.05)
        assert replay.t == pytest.approx(4.0, abs=0.011)
        assert "R2" in view.panel.status.content
        view.timeline.request(lambda timeline: timeline.jump(1))  # none later: said so
        clock.run(view, 0.3)
        assert replay.t == pytest.approx(4.0, abs=0.011)
        assert "No event (mode change, gesture, alarm) after t = 4.0 s." in (
            view.panel.replay.source.content
        )
        view.timeline.request(lambda timeline: timeline.scrub(3.0))  # another move: it goes
        clock.run(view, 0.3)
        assert "No event" not in view.panel.replay.source.content
        view.timeline.request(Timeline.back_to_live)
        clock.run(view, 1.0)
        assert view.timeline.replay is None and not session.paused
        assert session.state.t == pytest.approx(7.0, abs=0.02)
        assert "REPLAY" not in view.panel.status.content


def test_keep_running_replays_while_the_end_follows_live() -> None:
    clock = VirtualClock()
    with offline_view() as view:
        clock.run(view, 2.0)
        view.timeline.request(lambda timeline: timeline.set_keep_running(True))
        view.timeline.request(lambda timeline: timeline.scrub(1.0))
        clock.run(view, 1.0)
        assert not view.session.paused and view.session.state.t == pytest.approx(3.0, abs=0.02)
        assert view.timeline.replay.history.span[1] == pytest.approx(2.9, abs=0.11)
        shown = re.search(r"live running at ([\d.]+) s", view.panel.status.content)
        assert float(shown[1]) == pytest.approx(3.0, abs=0.26)  # the status is drawn at 4 Hz
        assert view.panel.replay.slider.max == pytest.approx(3.0, abs=0.31)  # as the status


def test_two_requests_in_one_tick_act_on_the_run_state_the_first_left() -> None:
    """The session applies a Pause or Resume only when it next advances: a second request of
    the same tick must not read the state from before the first."""
    clock = VirtualClock()
    with offline_view() as view:
        session = view.session
        clock.run(view, 1.0)
        view.timeline.request(lambda timeline: timeline.scrub(0.5))
        view.timeline.request(Timeline.back_to_live)  # same tick: the pause is undone
        clock.run(view, 1.0)
        assert view.timeline.replay is None and not session.paused
        assert session.state.t == pytest.approx(2.0, abs=0.02)
        view.timeline.request(lambda timeline: timeline.scrub(0.5))
        clock.run(view, 0.05)
        view.timeline.request(lambda timeline: timeline.set_keep_running(True))
        view.timeline.request(lambda timeline: timeline.set_keep_running(False))
        paused_at = session.state.t
        clock.run(view, 1.0)
        assert session.paused and session.state.t == paused_at
        view.timeline.request(Timeline.back_to_live)
        clock.run(view, 1.0)
        assert not session.paused and session.state.t == pytest.approx(paused_at + 1.0, abs=0.02)


def rewritten(recording: bytes, claim_rows: int | None = None, log_payload: bytes = b"") -> bytes:
    """`recording` copied by mcap's own writer, made hostile: its /signals channels claiming
    `claim_rows` messages in the summary (none written), or every /log payload replaced."""
    reader = make_reader(io.BytesIO(recording))
    summary = reader.get_summary()
    buffer = io.BytesIO()
    writer = Writer(buffer)
    writer.start()
    schemas = {s.id: writer.register_schema(s.name, s.encoding, s.data)
               for s in summary.schemas.values()}  # fmt: skip
    channels = {c.id: writer.register_channel(c.topic, c.message_encoding,
                                              schemas.get(c.schema_id, 0), c.metadata)
                for c in summary.channels.values()}  # fmt: skip
    for a in reader.iter_attachments():
        writer.add_attachment(a.log_time, a.create_time, a.name, a.media_type, a.data)
    signals = {channels[c.id] for c in summary.channels.values() if c.topic in SIGNAL_TOPICS}
    for _, channel, m in reader.iter_messages():
        if claim_rows is not None and channels[channel.id] in signals:
            continue
        payload = log_payload if log_payload and channel.topic == "/log" else m.data
        writer.add_message(channels[channel.id], m.log_time, payload, m.publish_time, m.sequence)
    if claim_rows is not None:
        writer._Writer__statistics.channel_message_counts.update(dict.fromkeys(signals, claim_rows))
    writer.finish()
    return buffer.getvalue()


def other_mcap() -> bytes:
    """A valid MCAP file of some other program (one JSON channel)."""
    buffer = io.BytesIO()
    writer = Writer(buffer)
    writer.start()
    schema = writer.register_schema("pose", "jsonschema", b"{}")
    channel = writer.register_channel("/pose", "json", schema)
    writer.add_message(channel, log_time=0, data=b"{}", publish_time=0)
    writer.finish()
    return buffer.getvalue()


def test_alarms_at_a_moment_are_those_raised_and_not_yet_cleared() -> None:
    assert alarms_at(EVENTS[:2]) == {}
    assert alarms_at(EVENTS[:3]) == {Alarm.TOO_CLOSE: "1.2 m"}
    assert alarms_at(EVENTS) == {}


def _upload(view, name: str, content: bytes) -> None:
    """What viser does with an upload: the file becomes the button's value, then the
    button's callback reads it (which drops it from the button)."""
    button = view.panel.replay.upload
    button._impl.value = UploadedFile(name, content)
    view.panel.replay._on_upload(button.value)
    assert button.value.content == b""


def test_open_recording_takes_mcap_and_run_csv_and_refuses_other_files() -> None:
    clock = VirtualClock()
    params = preset("paper").params
    times = np.arange(0.0, 20.0, 0.1)
    log = synthetic_log(times)
    fixes = [(1.0, np.array([1.0, 2.0, 3.0])), (2.0, np.array([4.0, 5.0, 6.0]))]
    events = [RunEvent(2.0, "retask", "gesture stay"), RunEvent(5.0, "alarm", "ALARM too far")]
    recording = mcap_bytes(RunRecord(log, params, "x", fixes, events))
    header = log.csv_text().splitlines()[0]
    letters = f"{header}\n{','.join('a' * len(COLUMNS))}\n".encode()
    with offline_view() as view:
        tab = view.panel.replay
        assert upload_cap(tab.upload._impl.uuid) == 64 * 2**20
        clock.run(view, 1.0)
        _upload(view, "run.mcap", recording)
        clock.run(view, 0.05)
        replay = view.timeline.replay
        assert replay.history.name == "run.mcap" and not replay.live and view.session.paused
        assert np.array_equal(replay.history.log.rows(), log.rows())
        assert [t for t, _ in replay.history.fixes] == [1.0, 2.0]
        assert np.array_equal(replay.history.fixes[1][1], fixes[1][1])
        assert [(e.t, e.kind, e.text) for e in replay.history.events] == [
            (e.t, e.kind, e.text) for e in events
        ]
        assert "REPLAY of run.mcap t = 0.0 s · live paused at 1.0 s" in view.panel.status.content
        _upload(view, "run.csv", log.csv_text().encode())
        clock.run(view, 0.05)
        assert view.timeline.replay.history.name == "run.csv"
        shown = view.timeline.replay
        for name, content, says in (
            ("notes.txt", b"hello", "neither an MCAP recording"),
            ("cut.mcap", recording[: len(recording) // 2], "cut.mcap"),
            ("cut.csv", log.csv_text().encode()[:-30], "line 201 has"),
            ("other.csv", b"t [s],speed [m/s]\n0,1\n", "missing x [m]"),
            ("letters.csv", letters, "line 2 holds a value that is no number"),
            ("other.mcap", other_mcap(), "no channel /signals/attitude"),
            ("claims.mcap", rewritten(recording, claim_rows=10**7), "claims 10000000 rows"),
            ("corrupt.mcap", rewritten(recording, log_payload=b"\xff" * 4), "(DecodeError"),
        ):
            _upload(view, name, content)
            clock.run(view, 0.05)
            assert says in tab.open_result.content and "Nothing changed" in tab.open_result.content
            assert view.timeline.replay is shown
        with replay_tab._OPENING:  # another tab's recording being read in this process
            _upload(view, "run.mcap", recording)
        clock.run(view, 0.05)
        assert "another recording is being opened" in tab.open_result.content
        assert view.timeline.replay is shown


def test_a_slider_drag_draws_every_part_at_most_once_a_scene_frame(monkeypatch) -> None:
    """A drag asks for a scrub every tick (100 Hz); the plots, trails and status follow it
    at the scene's 30 Hz, not at the tick rate, and the last moment asked for is drawn."""
    clock = VirtualClock()
    with offline_view() as view:
        clock.run(view, 2.0)
        drawn: list[float] = []
        show = view.plots.show_history
        monkeypatch.setattr(
            view.plots, "show_history", lambda log, *a: (drawn.append(log.n), show(log, *a))
        )
        for i in range(100):
            view.timeline.request(lambda timeline, t=i / 100: timeline.scrub(t))
            clock.run(view, 0.01)
        clock.run(view, 0.05)
        assert 25 <= len(drawn) <= 36
        assert view.timeline.replay.t == pytest.approx(0.99)
        assert drawn[-1] == view.timeline.replay.history.row_at(0.99) + 1


def test_a_replayed_moment_is_drawn_with_the_settings_it_was_run_with() -> None:
    """The site moved at t = 5 s: the moment at 2 s shows it where it was then, the moment at
    7 s where it is now, and the params a row is drawn with are those before or after it."""
    clock = VirtualClock()
    with offline_view() as view:
        session = view.session
        old = np.array(session.params.guidance.site_n, float)
        new = old + np.array([15.0, -10.0, 0.0])
        clock.run(view, 5.0)
        session.submit(ChangeParams({"guidance.site_n": new.tolist()}))
        clock.run(view, 3.0)
        for t, site in ((2.0, old), (7.0, new)):
            view.timeline.request(lambda timeline, t=t: timeline.scrub(t))
            clock.run(view, 0.05)
            assert np.allclose(view.scene.site.position, site)
        history = view.timeline.replay.history
        changed_at = history.param_changes[-1][0]
        assert changed_at == pytest.approx(5.0, abs=0.011)
        assert np.allclose(history.params_at(changed_at).guidance.site_n, old)  # logged before
        assert np.allclose(history.params_at(changed_at + 0.1).guidance.site_n, new)
        kept = len(session.param_history)  # paused (replaying): a drag's changes are one entry
        for k_p in (0.31, 0.32, 0.33):
            session.submit(ChangeParams({"gains.k_p": k_p}))
        clock.run(view, 0.05)
        assert len(session.param_history) == kept + 1
        assert session.param_history[-1][1].gains.k_p == 0.33


def test_a_recording_is_read_in_a_child_process_at_lower_priority() -> None:
    """console.apart: the job runs in another process (a parse there does not hold the
    server's interpreter), niced; its result and its exception come back; a child that
    dies is a ChildLostError, not a hang."""
    assert run_apart(os.getpid) != os.getpid()
    assert run_apart(os.nice, 0) == min(os.nice(0) + apart.NICE, 19)
    with pytest.raises(ValueError, match="invalid literal"):
        run_apart(int, "x")
    with pytest.raises(apart.ChildLostError, match="stopped"):
        run_apart(os._exit, 3)


SHADOWED_READ = """
from console.apart import run_apart
from sim.config import preset
from sim.playback import RecordingError, read_recording

if __name__ == "__main__":
    try:
        run_apart(read_recording, b"hello", "notes.txt", preset("paper").params)
    except RecordingError as error:
        print(error)
"""


def test_a_sim_folder_where_the_console_starts_does_not_shadow_the_child(tmp_path) -> None:
    """The forkserver preloads from the folder the console started in (Python 3.11 drops
    the sys.path it is handed): a `sim/` there made every read and evaluation fail."""
    shadow = tmp_path / "project"
    (shadow / "sim").mkdir(parents=True)
    (shadow / "sim" / "__init__.py").write_text("")
    (shadow / "sim" / "params.py").write_text("X = 1\n")
    script = tmp_path / "read.py"
    script.write_text(SHADOWED_READ)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONSAFEPATH"}
    done = subprocess.run(
        [sys.executable, str(script)], cwd=shadow, env=env, capture_output=True, text=True
    )
    assert "neither an MCAP recording" in done.stdout, done.stderr[-2000:]
