"""Scene geometry: the 3-sigma ellipsoid, the diver's heading, fading history, and the
fallback shapes when a mesh file is missing."""

from __future__ import annotations

import msgspec.msgpack
import numpy as np
import pytest
import viser
from console_testing import VirtualClock, offline_view
from foxglove.messages import SceneEntity
from mcap.records import Schema
from mcap_protobuf.decoder import DecoderFactory
from viser import _messages as viser_messages
from viser.infra._messages import Message as ViserMessage

import console.scene as scene
from console.camera import initial_camera
from console.logview import recent_rows
from console.replay import LoggedMoment
from sim.config import Scenario, preset, with_changes
from sim.frames import quat_to_rot, rot_to_quat, rot_z
from sim.log import COLUMNS, INDEX, Log
from sim.recording import _guidance


def test_the_ellipsoid_is_three_sigma_of_the_estimate_along_north_east_down() -> None:
    """The drawn uncertainty: semi-axes 3 sigma of the diagonal of the estimate's position
    covariance at t, along {N}'s axes (no turn), at least 3 mm."""
    assert scene.ellipsoid_axes([0.04, 0.25, 0.0]) == pytest.approx((0.6, 1.5, 0.003))
    with offline_view() as view:
        VirtualClock().run(view, 3.0)
        o = view.session.outputs
        view.scene.update_slow(o)
        sigmas = np.sqrt(o.diver_var[:3])
        np.testing.assert_allclose(view.scene.ellipsoid.scale, 3 * sigmas, rtol=1e-12)
        np.testing.assert_array_equal(view.scene.ellipsoid.wxyz, (1.0, 0.0, 0.0, 0.0))


def test_the_diver_turns_along_its_velocity_and_keeps_its_heading_when_still() -> None:
    still = np.array([1.0, 0.0, 0.0, 0.0])
    q = scene.heading_quaternion(np.array([0.0, 0.3, 0.0]), still)  # swimming east
    np.testing.assert_allclose(quat_to_rot(q) @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)
    assert scene.heading_quaternion(np.array([0.0, 0.001, 0.2]), q) is q


def test_history_fades_into_the_water_and_drops_old_points() -> None:
    times = np.array([0.0, 5.0, 10.0])
    points = np.arange(9.0).reshape(3, 3)
    shown, colors = scene.faded(times, points, t=10.0, fade_s=8.0, color=(255, 0, 0))
    np.testing.assert_array_equal(shown, points[1:])
    np.testing.assert_array_equal(colors[-1], (255, 0, 0))  # newest: full colour
    assert colors[0][0] < 255 and colors[0][2] > 0  # older: towards the water colour


def test_recent_rows_are_every_nth_row_of_the_window_ending_with_the_newest() -> None:
    """console.logview.recent_rows (plots, trails): the rows of the last window_s, every
    n-th counted back from the newest so that at most max_points remain."""
    log = Log.with_capacity(1000)
    log.data[:1000, INDEX["t"]] = 0.1 * np.arange(1000)
    log.data[:1000, INDEX["range"]] = np.arange(1000) ** 2
    cases = ((1000, 60.0, 240), (1000, 60.0, 7), (350, 60.0, 240), (1, 60.0, 240),
             (1000, 1e9, 100), (600, 0.05, 240))  # fmt: skip
    for n, window_s, max_points in cases:
        log.n = n
        got = recent_rows(log, ("t", "range"), window_s, max_points)
        t = 0.1 * np.arange(n)
        in_window = np.flatnonzero(t >= t[-1] - window_s)
        stride = -(-len(in_window) // max_points)
        want = in_window[::-1][::stride][::-1]  # every stride-th, back from the newest
        np.testing.assert_array_equal(got[:, 0], t[want])
        np.testing.assert_array_equal(got[:, 1], want.astype(float) ** 2)
        assert got[-1, 0] == t[-1] and len(got) <= max_points


def test_the_auv_body_turns_while_its_label_frame_only_moves() -> None:
    """/auv/body holds the vehicle's attitude and /auv, its parent with the label and the
    range ring, never turns; a frame moves the AUV with one position and one orientation
    message."""
    with offline_view() as view:
        clock = VirtualClock()
        clock.run(view, 3.0)
        sent: list = []
        interface = view.scene.scene._websock_interface
        queue = interface.queue_message
        interface.queue_message = lambda message: (sent.append(message), queue(message))
        view.scene.update_fast(view.session.outputs)
        o = view.session.outputs
        np.testing.assert_allclose(view.scene.auv.position, o.eta[:3])
        np.testing.assert_array_equal(view.scene.auv.wxyz, (1.0, 0.0, 0.0, 0.0))
        np.testing.assert_allclose(quat_to_rot(view.scene.auv_body.wxyz), o.R_nb, atol=1e-12)
        assert abs(o.eta[5]) > 0.05  # the vehicle has turned by now
        assert view.scene.labels["/auv"].label.name.startswith("/auv/")
        names = [(type(m).__name__, m.name) for m in sent if m.name.startswith("/auv")]
        assert sorted(names) == [
            ("SetOrientationMessage", "/auv/body"), ("SetPositionMessage", "/auv")
        ]  # fmt: skip


def test_the_diver_and_the_path_turn_as_soon_as_they_change_and_only_then() -> None:
    """The diver's orientation is drawn again only when its velocity changes, the path's
    only when {T} turns: each change shows in the frame it happens, a repeat sends nothing."""
    with offline_view() as view:
        VirtualClock().run(view, 1.0)
        sent: list = []
        interface = view.scene.scene._websock_interface
        queue = interface.queue_message
        interface.queue_message = lambda message: (sent.append(message), queue(message))
        o = view.session.outputs

        def swimming(v_n, psi_t):
            return o._replace(diver=o.diver._replace(v_n=np.array(v_n)),
                              guidance=o.guidance._replace(psi_t=psi_t))  # fmt: skip

        def turned() -> list[str]:
            return sorted(m.name for m in sent if m.name in ("/diver/body", "/diver_hat/path"))

        def forward(handle) -> np.ndarray:
            return quat_to_rot(handle.wxyz) @ [1.0, 0.0, 0.0]

        view.scene.update_fast(swimming([0.0, 0.3, 0.0], 0.4))  # east, {T} turned
        np.testing.assert_allclose(forward(view.scene.diver_body), [0, 1, 0], atol=1e-12)
        np.testing.assert_allclose(view.scene.path.wxyz, rot_to_quat(rot_z(0.4)), atol=1e-12)
        assert turned() == ["/diver/body", "/diver_hat/path"]
        sent.clear()
        view.scene.update_fast(swimming([0.0, 0.3, 0.0], 0.4))
        assert turned() == []
        view.scene.update_fast(swimming([0.3, 0.0, 0.0], 0.4))  # north
        np.testing.assert_allclose(forward(view.scene.diver_body), [1, 0, 0], atol=1e-12)
        assert turned() == ["/diver/body"]


def test_missing_meshes_fall_back_to_boxes(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(scene, "asset_bytes", lambda name: None)
    with offline_view() as view:
        VirtualClock().run(view, 0.3)
        node = view.scene.scene.get_handle_by_name("/auv/body/model")
        assert type(node).__name__ == "BoxHandle"
        assert view.session.state.t > 0.2  # and the console runs


def ellipse_row(psi_t: float):
    """(params, log row): an ellipse path (6 m x 3 m) in a target frame turned by psi_t."""
    ellipse = {"guidance.path_shape": "ellipse", "guidance.ellipse_axes": [6.0, 3.0],
               "guidance.target_frame": "diver"}  # fmt: skip
    row = np.zeros(len(COLUMNS))
    row[INDEX["psi_t"]] = psi_t
    return with_changes(preset("paper").params, ellipse), row


def test_the_drawn_path_is_the_ellipse_turned_with_the_target_frame() -> None:
    params, row = ellipse_row(0.7)
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        view = scene.SceneView(server.scene, lambda _: None, params)
        view.update_fast(LoggedMoment(row, params))
        assert view.path.scale == (6.0, 3.0, 1.0)
        np.testing.assert_allclose(view.path.wxyz, rot_to_quat(rot_z(0.7)), atol=1e-12)
    finally:
        server.stop()
    schema = SceneEntity.get_schema()
    decode = DecoderFactory().decoder_for(
        "protobuf", Schema(id=1, name=schema.name, encoding=schema.encoding, data=schema.data)
    )
    (line,) = decode(_guidance(row, params).encode()).lines  # the same path in run.mcap
    drawn = np.array([[p.x, p.y, p.z] for p in line.points]) @ rot_z(0.7)  # back into {T}
    np.testing.assert_allclose(np.hypot(drawn[:, 0] / 6.0, drawn[:, 1] / 3.0), 1.0, atol=1e-12)


def test_the_cameras_frame_the_ellipses_longer_axis() -> None:
    circle = preset("paper")
    wide = {"guidance.path_shape": "ellipse", "guidance.ellipse_axes": [8.0, 4.0]}
    ellipse = Scenario(circle.name, "", with_changes(circle.params, wide))

    def distance(scenario: Scenario) -> float:
        position, look_at = initial_camera(scenario)
        return float(np.linalg.norm(position - look_at))

    assert distance(ellipse) == pytest.approx(distance(circle) + 2 * (8.0 - 4.0))


def test_the_fast_pose_serializer_gives_viser_s_own_bytes() -> None:
    """console.scene's serializer for the pose messages against viser's generic one (the
    base class's), through msgpack: the same bytes for floats, numpy scalars, ints,
    negative zero, infinities and NaN, and for an owner set."""
    assert scene.serialize_fast()
    rng = np.random.default_rng(3)
    for message_type, field in scene.POSE_MESSAGES:
        assert message_type.as_serializable_dict is not ViserMessage.as_serializable_dict
        n = 3 if field == "position" else 4
        values = [
            tuple(rng.normal(size=n).tolist()),
            tuple(np.float32(v) for v in rng.normal(size=n)),
            tuple(range(-1, n - 1)),
            (-0.0, float("inf"), float("nan"), 1e308)[:n],
        ]
        for value in values:
            for owner in (None, "client-3"):
                message = message_type("/auv", value)
                if owner is not None:
                    message.owner = owner
                generic = ViserMessage.as_serializable_dict(message, [])
                assert msgspec.msgpack.encode(message.as_serializable_dict([])) == (
                    msgspec.msgpack.encode(generic)
                ), (field, value, owner)


def test_the_fast_update_serializer_gives_viser_s_own_bytes() -> None:
    """console.scene's serializer for prop updates against viser's generic one: the same
    msgpack bytes and binary buffers for every update a session queues in 5 s (plots,
    trails, clouds, labels, status), and for values of every kind viser converts."""
    captured: list = []
    with offline_view() as view:
        clock = VirtualClock()
        clock.run(view, 1.0)
        interface = view.scene.scene._websock_interface
        queue = interface.queue_message
        interface.queue_message = lambda message: (captured.append(message), queue(message))
        clock.run(view, 5.0)
    assert scene.serialize_fast()
    updates = [m for m in captured if isinstance(m, tuple(t for t, _ in scene.UPDATE_MESSAGES))]
    assert {type(m).__name__ for m in updates} == {"GuiUpdateMessage", "SceneNodeUpdateMessage"}
    odd = {
        "floats": (np.float32(0.5), np.float64(-0.0), float("nan"), 1e308),
        "ints": [np.int16(-3), 7, True, np.bool_(False)],
        "strided": np.arange(12.0).reshape(3, 4)[:, ::2],
        "nested": {"a": (np.arange(3, dtype=np.uint8), None, "text", np.str_("s"))},
        "axis": viser.uplot.Axis(stroke="#fff", space=20),
    }
    updates.append(viser_messages.GuiUpdateMessage("uuid-1", odd))
    updates.append(viser_messages.SceneNodeUpdateMessage("/node", odd, owner="client-2"))
    for message in updates:
        for buffers_of in (list, lambda: None):
            ours, theirs = buffers_of(), buffers_of()
            generic = ViserMessage.as_serializable_dict(message, theirs)
            fast = message.as_serializable_dict(ours)
            assert msgspec.msgpack.encode(fast) == msgspec.msgpack.encode(generic), message
            if ours is not None:
                assert [bytes(b) for b in ours] == [bytes(b) for b in theirs]


def test_the_scene_is_lit_without_shadows_or_an_environment_map() -> None:
    """Software WebGL (a laptop without a GPU) draws about 1.5 times the frames without
    them (bench/bench_client_fps.py)."""
    from viser import _messages

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    sent: list = []
    try:
        interface = server.scene._websock_interface
        queue = interface.queue_message
        interface.queue_message = lambda message: (sent.append(message), queue(message))
        scene.SceneView(server.scene, lambda _: None, preset("paper").params)
    finally:
        server.stop()
    lights = [m for m in sent if isinstance(m, _messages.EnableLightsMessage)]
    maps = [m for m in sent if isinstance(m, _messages.EnvironmentMapMessage)]
    assert [(m.enabled, m.cast_shadow) for m in lights] == [(True, False)]
    assert [(m.hdri_data, m.environment_intensity) for m in maps] == [(None, 0.0)]
