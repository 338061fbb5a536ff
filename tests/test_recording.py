"""run.mcap read back with the `mcap` reader (not the writer's code), every message decoded
with its own schema: protobuf from the schema's descriptors, JSON checked against its
JSON schema."""

import io
import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from scipy.spatial.transform import Rotation

import console.export
from console.export import export
from console.session import ChangeParams, Session, SessionSnapshot, SetSpeed, Snapshot
from sim import commands as cmd
from sim.cli import main
from sim.commands import Gesture
from sim.config import preset, with_changes
from sim.log import COLUMNS, Log
from sim.playback import read_recording
from sim.recording import RunEvent, RunRecord, mcap_bytes, mode_events

SCENE_TOPICS = {"/scene/bodies", "/scene/guidance", "/scene/fixes"}
TF_TOPICS = {"/tf_static", "/tf/auv", "/tf/diver"}
SIGNAL_TOPICS = {
    f"/signals/{g}"
    for g in ("vehicle", "diver", "path", "attitude", "current", "thrusters", "modes")
}
JSON_TYPES = {"number": (int, float), "null": (type(None),), "string": (str,), "object": (dict,)}


def check_json(message: dict, schema: dict) -> None:
    """The subset of JSON schema the recordings use: required keys, property types."""
    assert set(schema["required"]) <= set(message) <= set(schema["properties"])
    for key, value in message.items():
        types = schema["properties"][key]["type"]
        allowed = sum((JSON_TYPES[t] for t in np.atleast_1d(types)), ())
        assert isinstance(value, allowed), (key, value)


def read_all(source):
    """(summary, {topic: [(log_time, decoded)]}, metadata, attachments) of an MCAP file."""
    reader, protobuf = make_reader(source), DecoderFactory()
    summary = reader.get_summary()
    messages: dict[str, list] = {}
    for schema, channel, message in reader.iter_messages():
        if channel.message_encoding == "json":
            decoded = json.loads(message.data)
            check_json(decoded, json.loads(schema.data))
        else:
            decoded = protobuf.decoder_for(channel.message_encoding, schema)(message.data)
        messages.setdefault(channel.topic, []).append((message.log_time, decoded))
    metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    attachments = {a.name: a.data for a in reader.iter_attachments()}
    return summary, messages, metadata, attachments


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("run200")
    assert main(["run", "--duration", "200", "--out", str(out), "--no-report"]) == 0
    return out


@pytest.fixture(scope="module")
def col(run_dir):
    """The run.csv columns by name."""
    rows = np.loadtxt(run_dir / "run.csv", delimiter=",", skiprows=1)
    return {name: rows[:, i] for i, name in enumerate(COLUMNS)}


def rotation(q) -> Rotation:
    return Rotation.from_quat([q.x, q.y, q.z, q.w])


@pytest.fixture(scope="module")
def recording(run_dir):
    with open(run_dir / "run.mcap", "rb") as f:
        return read_all(f)


def test_a_200_s_run_has_its_channels_counts_and_time_span(run_dir, recording):
    summary, messages, metadata, attachments = recording
    topics = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    assert set(topics) == (
        SCENE_TOPICS | TF_TOPICS | SIGNAL_TOPICS | {"/signals/errors", "/log", "/params"}
    )
    assert {topics[t] for t in SCENE_TOPICS} == {"foxglove.SceneUpdate"}
    assert {topics[t] for t in TF_TOPICS} == {"foxglove.FrameTransform"}
    assert topics["/log"] == "foxglove.Log"
    counts = {
        c.topic: summary.statistics.channel_message_counts[c.id] for c in summary.channels.values()
    }
    rows = np.loadtxt(run_dir / "run.csv", delimiter=",", skiprows=1)
    assert len(rows) == 2000  # 10 Hz log rows: the scene is drawn at each
    for topic in SIGNAL_TOPICS | {"/signals/errors", "/tf/auv", "/tf/diver", "/scene/guidance"}:
        assert counts[topic] == 2000, topic
    assert counts["/tf_static"] == counts["/scene/bodies"] == 1
    assert 190 <= counts["/scene/fixes"] <= 200  # 1 Hz fixes, delivered after their delay
    assert summary.statistics.message_start_time == 0
    assert summary.statistics.message_end_time == round(199.9e9)
    assert {t for topic in messages for t, _ in messages[topic]} >= {0, round(199.9e9)}
    assert metadata["scenario"]["name"] == "paper" and metadata["scenario"]["seed"] == "0"
    params = json.loads(attachments["params.json"])
    assert params["duration"] == 200.0 and params["guidance"]["r_safe"] > 0
    figures = json.loads((run_dir / "metrics.json").read_text())
    assert json.loads(attachments["metrics.json"])["range_rmse_m"] == figures["range_rmse_m"]
    assert float(metadata["metrics"]["range_rmse_m"]) == pytest.approx(figures["range_rmse_m"])


def test_the_signal_channels_carry_every_run_csv_column(run_dir, recording):
    _, messages, _, _ = recording
    rows = np.loadtxt(run_dir / "run.csv", delimiter=",", skiprows=1)
    seen = {}
    for topic in SIGNAL_TOPICS:
        for i, (log_time, m) in enumerate(messages[topic]):
            assert log_time == round(m["t"] * 1e9)
            if i == 1234:
                seen.update({k: v for k, v in m.items() if not k.endswith("_name")})
    assert set(seen) == set(COLUMNS)
    for name, value in seen.items():
        assert value == pytest.approx(rows[1234, COLUMNS.index(name)], rel=1e-8, abs=1e-12)
    modes = messages["/signals/modes"][0][1]
    assert (modes["position_mode_name"], modes["heading_mode_name"]) == ("follow", "auto")


def test_transforms_place_the_auv_and_diver_of_the_log(col, recording):
    _, messages, _, _ = recording
    k = 1500
    t_ns, tf = messages["/tf/auv"][k]
    assert t_ns == round(col["t"][k] * 1e9)
    assert (tf.parent_frame_id, tf.child_frame_id) == ("world", "auv")
    p = tf.translation
    assert [p.x, p.y, p.z] == pytest.approx([col["x"][k], col["y"][k], col["z"][k]], abs=1e-6)
    expected = Rotation.from_euler("ZYX", [col["psi"][k], col["theta"][k], col["phi"][k]])
    assert (rotation(tf.rotation) * expected.inv()).magnitude() == pytest.approx(0.0, abs=1e-6)
    _, diver = messages["/tf/diver"][k]
    d = diver.translation
    assert [d.x, d.y, d.z] == pytest.approx([col[f"diver_{a}"][k] for a in "xyz"], abs=1e-6)
    yaw = rotation(diver.rotation)
    swim = np.arctan2(col["diver_vy"][k], col["diver_vx"][k])  # the paper's diver: 45 deg
    assert yaw.as_euler("ZYX")[0] == pytest.approx(swim, abs=1e-6)
    _, static = messages["/tf_static"][0]
    down = rotation(static.rotation)
    assert down.apply([0.0, 0.0, 1.0]) == pytest.approx([0.0, 0.0, -1.0])  # NED z is drawn down


def test_the_scene_draws_the_estimate_its_3_sigma_ellipsoid_and_the_path(col, recording):
    _, messages, _, _ = recording
    k = 700
    _, update = messages["/scene/guidance"][k]
    (entity,) = update.entities
    marker, ellipsoid, p_d, p_d_site = entity.spheres
    hat = [col[f"diver_hat_{a}"][k] for a in "xyz"]
    assert [
        marker.pose.position.x,
        marker.pose.position.y,
        marker.pose.position.z,
    ] == pytest.approx(hat)
    sigma = np.sqrt([col[f"diver_var_{a}"][k] for a in "xyz"])
    assert [ellipsoid.size.x, ellipsoid.size.y, ellipsoid.size.z] == pytest.approx(6 * sigma)
    assert p_d.pose.position.x == pytest.approx(col["p_d_x"][k])
    assert p_d_site.pose.position.y == pytest.approx(col["p_d_site_y"][k])
    (circle,) = entity.lines
    radii = [np.hypot(pt.x, pt.y) for pt in circle.points]
    r_safe = preset("paper").params.guidance.r_safe
    assert radii == pytest.approx([r_safe] * len(radii))
    _, bodies = messages["/scene/bodies"][0]
    assert {e.frame_id for e in bodies.entities} == {"auv", "diver"}
    assert all(e.frame_locked for e in bodies.entities)
    _, fixes = messages["/scene/fixes"][-1]
    alphas = [s.color.a for s in fixes.entities[0].spheres]
    assert 10 <= len(alphas) <= 13 and alphas[-1] == pytest.approx(1.0) and alphas[0] < 0.2


def test_events_become_foxglove_logs_at_their_time():
    params = with_changes(preset("paper").params, {"duration": 1.0})
    log = Log.with_capacity(3)
    log.data[:3] = 0.0
    log.n = 3
    log.data[:3, COLUMNS.index("t")] = (0.0, 0.1, 0.2)
    log.data[2, COLUMNS.index("position_mode")] = 1  # follow -> hold at t = 0.2
    events = mode_events(log)
    assert [(e.t, e.text) for e in events] == [
        (0.0, "position mode follow"),
        (0.0, "heading mode auto"),
        (0.2, "position mode hold"),
    ]
    alarm = RunEvent(0.15, "alarm", "ALARM range: 0.8 m")
    data = mcap_bytes(RunRecord(log, params, "synthetic", events=[*events, alarm]))
    _, messages, metadata, attachments = read_all(io.BytesIO(data))
    logs = {m.message: (t, m) for t, m in messages["/log"]}
    t_ns, m = logs["ALARM range: 0.8 m"]
    assert t_ns == 150_000_000 and m.level == 3 and m.name == "alarm"  # 3: WARNING
    assert (m.timestamp.seconds, m.timestamp.nanos) == (0, 150_000_000)
    assert logs["position mode hold"][1].level == 2 and logs["position mode hold"][0] == 200_000_000
    assert "metrics" not in metadata and "metrics.json" not in attachments


def test_no_mcap_skips_the_recording(tmp_path):
    assert main(["run", "--duration", "2", "--out", str(tmp_path), "--no-report", "--no-mcap"]) == 0
    assert (tmp_path / "run.csv").exists() and not (tmp_path / "run.mcap").exists()


def test_the_error_channel_holds_the_fig_7_errors(col, recording):
    _, messages, _, _ = recording
    k = 1800
    _, m = messages["/signals/errors"][k]
    truth = np.array([col[f"diver_{a}"][k] for a in "xyz"])
    estimate = np.array([col[f"diver_hat_{a}"][k] for a in "xyz"])
    assert m["diver_position_error"] == pytest.approx(np.linalg.norm(estimate - truth), rel=1e-6)
    assert m["range_error"] == pytest.approx(col["range"][k] - 4.0, abs=1e-6)
    site = preset("paper").params.site
    bearing = np.arctan2(site[1] - col["y"][k], site[0] - col["x"][k])
    assert m["bearing_to_site_error"] == pytest.approx(
        np.angle(np.exp(1j * (col["psi"][k] - bearing))), abs=1e-6
    )


def test_the_shipped_layout_shows_what_the_recording_holds(recording):
    _, messages, _, _ = recording
    layout = json.loads((Path(__file__).parents[1] / "docs" / "foxglove-layout.json").read_text())
    panels = layout["configById"]

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(layout["layout"])) == sorted(panels)
    assert {p.split("!")[0] for p in panels} == {"3D", "Plot", "StateTransitions", "RosOut"}
    paths = [s["value"] for p in panels.values() for s in p.get("paths", [])]
    assert len(paths) >= 14
    for path in paths:
        topic, field = path.split(".")[:2]
        assert field in messages[topic][0][1], path
    assert set(panels["3D!scene"]["topics"]) == SCENE_TOPICS
    assert panels["RosOut!log"]["topicToRender"] == "/log"


def test_a_console_session_downloads_as_mcap():
    session = Session(preset("paper"))
    session.submit(SetSpeed(10.0))
    for _ in range(12):  # about 6 s of sim time
        session.advance(0.05)
    session.submit(cmd.DiverGesture(Gesture.STAY))
    for _ in range(4):
        session.advance(0.05)
    request = Snapshot()
    session.submit(request)
    session.advance(0.0)
    snapshot = request.reply.result()
    name, content = export(snapshot, "mcap")
    assert name.endswith("-run.mcap")
    _, messages, metadata, attachments = read_all(io.BytesIO(content))
    assert any(m.message.startswith("gesture ‘stay’") for _, m in messages["/log"])
    assert len(messages["/scene/fixes"]) == len(snapshot.fixes) >= 5
    assert len(messages["/signals/vehicle"]) == snapshot.log.n > 50
    assert metadata["scenario"]["name"] == "paper" and "metrics.json" in attachments


def test_a_recording_draws_each_row_with_the_settings_it_was_run_with() -> None:
    """r_safe 4 m, then 7 m from t = 3 s: /params holds both, the path and the range error
    of each row use its own, and the console reads the changes back for its replay."""
    session = Session(preset("paper"))
    session.submit(SetSpeed(10.0))
    for _ in range(6):  # 3 s
        session.advance(0.05)
    changed_at = session.state.t
    session.submit(ChangeParams({"guidance.r_safe": 7.0}))
    for _ in range(6):
        session.advance(0.05)
    request = Snapshot()
    session.submit(request)
    session.advance(0.0)
    _, content = export(request.reply.result(), "mcap")
    _, messages, _, attachments = read_all(io.BytesIO(content))
    changes = [(t / 1e9, m["params"]["guidance"]["r_safe"]) for t, m in messages["/params"]]
    assert changes == [(0.0, 4.0), (pytest.approx(changed_at), 7.0)]
    assert json.loads(attachments["params.json"])["guidance"]["r_safe"] == 7.0  # at the end
    for t, update in messages["/scene/guidance"]:
        (circle,) = update.entities[0].lines
        radius = np.hypot(circle.points[0].x, circle.points[0].y)
        assert radius == pytest.approx(7.0 if t / 1e9 > changed_at + 1e-9 else 4.0), t
    ranges = {round(m["t"], 6): m["range"] for _, m in messages["/signals/diver"]}
    for _, m in messages["/signals/errors"]:
        r_safe = 7.0 if m["t"] > changed_at + 1e-9 else 4.0
        assert m["range_error"] == pytest.approx(ranges[round(m["t"], 6)] - r_safe)
    record = read_recording(content, "run.mcap", preset("paper").params)
    assert [(t, p.guidance.r_safe) for t, p in record.param_changes] == changes


def test_the_console_replay_page_covers_the_last_ten_minutes(monkeypatch) -> None:
    """Building the page costs CPU per simulated minute: the download keeps its last 600 s."""
    pages: list[RunRecord] = []
    monkeypatch.setattr(console.export, "html_text", lambda record: pages.append(record) or "")
    times = np.arange(0.0, 900.0, 0.1)
    data = np.zeros((len(times), len(COLUMNS)))
    data[:, 0] = times
    fixes = tuple((t, np.zeros(3)) for t in np.arange(0.0, 900.0, 1.0))
    snapshot = SessionSnapshot(
        Log(data, len(times), len(times)), preset("paper").params, (), "paper", fixes
    )
    name, _ = export(snapshot, "html")
    (record,) = pages
    assert name.endswith("-run.html") and console.export.HTML_SPAN_S == 600.0
    assert record.log.column("t")[[0, -1]] == pytest.approx([299.9, 899.9], abs=0.11)
    assert record.fixes[0][0] == 300.0 and len(record.fixes) == 600
