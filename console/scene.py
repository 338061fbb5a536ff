"""The 3D scene, drawn directly in NED: x north, y east, z down (the viewer's up is -z).

Node tree (every pose in {N} unless nested):

| node                    | what                                                     |
|-------------------------|----------------------------------------------------------|
| /seabed                 | seabed grid at SEABED_DEPTH_M; water-coloured fog         |
| /auv                    | at the AUV without turning: its label, the range ring     |
| /auv/body               | body frame {B} with its axes; /auv/body/model the ROV     |
| /diver                  | the true diver, turned along its velocity                 |
| /diver_hat              | the estimated diver: marker, 3-sigma ellipsoid, the path |
| /p_d, /p_d_site         | p_d(gamma) and p_d(gamma_d) (or the R2 goal)              |
| /site                   | the mission site marker                                   |
| /handles/diver, /site   | drag gizmos (transform controls) beside what they move    |
| <node>/label, /leader   | a label beside its node on a leader line                  |
| /fixes                  | USBL fixes, fading out over FIX_FADE_S                    |
| /trail/auv, /trail/diver| trails, fading with age                                   |
| /current                | true (cyan) and estimated (orange) current at the AUV     |

`update_fast` moves what moves every frame (about 30 Hz); `update_slow` (about 5 Hz) redraws
what changes slowly. A dragged gizmo queues a command and is not moved by the view while
the drag lasts.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Callable, Sequence
from dataclasses import dataclass, is_dataclass

import numpy as np
import viser
from viser import _messages as viser_messages
from viser.infra._messages import wire_field_names

from console.assets import asset_bytes
from console.logview import recent_rows
from console.session import ChangeParams, SessionCommand
from console.tuning import AREA_HALF_WIDTH_M, SEABED_DEPTH_M, clamp_position
from sim import commands as cmd
from sim.frames import rot_to_quat, rot_z, rot_zyx
from sim.guidance import path_axes
from sim.log import Log
from sim.loop import Outputs
from sim.params import CameraParams, Localisation, PositionMode, SimParams

Color = tuple[int, int, int]
AUV_COLOR: Color = (255, 176, 0)
DIVER_COLOR: Color = (240, 244, 248)
ESTIMATE_COLOR: Color = (43, 179, 192)
P_D_COLOR: Color = (255, 214, 10)
P_D_SITE_COLOR: Color = (150, 110, 255)
FIX_COLOR: Color = (255, 70, 160)
CURRENT_COLOR: Color = (60, 200, 255)
CURRENT_HAT_COLOR: Color = (255, 140, 40)
SITE_COLOR: Color = (225, 30, 40)
WATER_COLOR: Color = (6, 30, 44)

SENSOR_COLOR: Color = (120, 255, 170)  # LBL transponders, camera frustum, range ring
FIX_FADE_S = 12.0  # sim s for a fix to fade out
TRAIL_S = 120.0  # sim s of trail
TRAIL_POINTS = 400
CURRENT_ARROW_M_PER_MPS = 12.0  # arrow length per m/s of current
CURRENT_ANCHOR_ABOVE_M = 3.0  # above the AUV label (1.8 m up), so their texts never overlap
TRAIL_COLUMNS = ("t", "x", "y", "z", "diver_x", "diver_y", "diver_z")
MODEL_SCALE = 2.0  # meshes drawn larger than life so they read at mission scale
AUV_SCALE = 3.0  # the AUV (0.46 m long) larger still: it is what the operator watches
HANDLE_SIZE_PX = 45.0
# Each drag gizmo floats this far beside (east) and above what it drags, on a leader line,
# so that it never hides the object; the labels sit on the other side.
HANDLE_OFFSET_M = {"diver": (0.0, -2.2, -2.4), "site": (0.0, -2.2, -4.2)}
LEADER_COLOR: Color = (150, 170, 180)
LABEL_CHOICES = ("All", "Main", "Off")  # Main: the AUV, the diver and the mission site
LABELS_MERGE_M = 1.5  # p_d(γ) and p_d(γ_d) closer than this share one label


@dataclass
class SceneLabel:
    """A label and its leader line (None for a label that rides on an arrow)."""

    label: viser.LabelHandle
    leader: viser.LineSegmentsHandle | None
    main: bool

    def show(self, visible: bool) -> None:
        for handle in (self.label, self.leader):
            if handle is not None and handle.visible != visible:
                handle.visible = visible


def faded(
    times: np.ndarray, points: np.ndarray, t: float, fade_s: float, color: Color
) -> tuple[np.ndarray, np.ndarray]:
    """(points, colours) younger than fade_s, blended into the water colour with age."""
    live = times > t - fade_s
    age = np.clip((t - times[live]) / fade_s, 0.0, 1.0)[:, None]
    colors = (1.0 - age) * np.array(color) + age * np.array(WATER_COLOR)
    return points[live].astype(np.float32), colors.astype(np.uint8)


def heading_quaternion(v_n: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """Orientation that points a body x axis along v_n (yaw and pitch), or `fallback`
    when v_n is too slow to define a direction."""
    horizontal = math.hypot(v_n[0], v_n[1])
    if horizontal < 0.02:
        return fallback
    pitch = -math.atan2(v_n[2], horizontal)
    return rot_to_quat(rot_zyx(0.0, pitch, math.atan2(v_n[1], v_n[0])))


def move(handle: viser.SceneNodeHandle, position: np.ndarray) -> None:
    """`handle.position = position` at a fifth of the cost, for the poses drawn at the
    scene and slow rates: viser's setter casts the value and compares it with np.allclose (0.11 ms
    a call against 0.02 ms, measured on the loaded reference machine; see
    bench/bench_view.py). An exact comparison skips a node that did not move. Private
    viser state: the handle's impl and the SceneApi that queues its messages."""
    _set_pose(handle, "position", position, viser_messages.SetPositionMessage)


def turn(handle: viser.SceneNodeHandle, wxyz: np.ndarray) -> None:
    """`handle.wxyz = wxyz`, as cheaply as `move`."""
    _set_pose(handle, "wxyz", wxyz, viser_messages.SetOrientationMessage)


def _set_pose(handle, attr: str, value: np.ndarray, message_type) -> None:
    impl = handle._impl
    if impl.removed:  # as viser's setter refuses
        return
    current = getattr(impl, attr)
    new = value.tolist() if isinstance(value, np.ndarray) else [float(v) for v in value]
    if new == current.tolist():
        return
    current[:] = new
    impl.api._queue_scene_message(message_type(impl.name, tuple(new)))


POSE_MESSAGES = (
    (viser_messages.SetPositionMessage, "position"),
    (viser_messages.SetOrientationMessage, "wxyz"),
)


UPDATE_MESSAGES = (
    (viser_messages.GuiUpdateMessage, ("uuid", "updates")),
    (viser_messages.SceneNodeUpdateMessage, ("name", "updates", "owner")),
)


def serialize_fast() -> bool:
    """Give viser's pose messages (two thirds of the messages a session sends, about 150 a
    second) and its prop updates (plots, trails, status: about 70) serializers of their own:
    viser's generic one walks each field through its type hints (10 us a pose message
    against 1 us), on the event loop that every session of the process shares. The same
    dict comes out (tests/test_console_scene.py). Left as viser's, and False, if the
    messages' wire fields are not the ones written here."""
    if any(wire_field_names(m) != ("name", field, "owner") for m, field in POSE_MESSAGES) or any(
        wire_field_names(m) != fields for m, fields in UPDATE_MESSAGES
    ):
        return False
    for message_type, field in POSE_MESSAGES:
        message_type.as_serializable_dict = _pose_serializer(message_type.__name__, field)
    for message_type, fields in UPDATE_MESSAGES:
        message_type.as_serializable_dict = _update_serializer(message_type.__name__, fields)
    return True


def _pose_serializer(type_name: str, field: str) -> Callable[..., dict]:
    def as_serializable_dict(message, binary_buffers: list | None = None) -> dict:
        return {
            "name": message.name,
            field: tuple([float(v) for v in getattr(message, field)]),
            "owner": message.owner,
            "type": type_name,
        }

    return as_serializable_dict


def _update_serializer(type_name: str, fields: tuple[str, ...]) -> Callable[..., dict]:
    """For a message of string fields and `updates`, a dict of props (their values as
    viser's generic serializer gives a value annotated Any)."""

    def as_serializable_dict(message, binary_buffers: list | None = None) -> dict:
        out = {
            name: _wire(message.updates, binary_buffers)
            if name == "updates"
            else getattr(message, name)
            for name in fields
        }
        out["type"] = type_name
        return out

    return as_serializable_dict


def _wire(value, binary_buffers: list | None):
    """viser.infra._messages._prepare_for_serialization(value, Any, binary_buffers) without
    looking up type hints: the exact types of plot and scene props first (what viser's
    branches give them), then viser's branches in its order."""
    kind = type(value)
    if kind is str or kind is float:
        return value
    if kind is tuple:
        return tuple([_wire(v, binary_buffers) for v in value])
    if kind is np.ndarray:
        return _binary(value, binary_buffers)
    if kind is dict:
        return {k: _wire(v, binary_buffers) for k, v in value.items()}
    if isinstance(value, np.floating):
        return float(value)
    if kind is int or isinstance(value, np.integer):
        return int(value)
    if kind is bool or isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.generic):
        return value.item()
    if is_dataclass(kind):
        return _wire(vars(value), binary_buffers)
    if isinstance(value, tuple):
        return tuple([_wire(v, binary_buffers) for v in value])
    if isinstance(value, np.ndarray):
        return _binary(value, binary_buffers)
    if isinstance(value, list):
        return [_wire(v, binary_buffers) for v in value]
    if isinstance(value, dict):
        return {k: _wire(v, binary_buffers) for k, v in value.items()}
    return value


def _binary(value: np.ndarray, binary_buffers: list | None):
    """An array as viser sends it: a placeholder for a buffer after the message, or inline."""
    data = value.data if value.flags.c_contiguous else value.copy().data
    if binary_buffers is None:
        return data
    binary_buffers.append(data)
    return {"__binary_index": len(binary_buffers) - 1, "dtype": value.dtype.str}


def assign(handle: viser.SceneNodeHandle | viser.GuiUplotHandle, name: str, value) -> None:
    """`setattr(handle, name, value)` for a prop drawn at the slow, history or plot rate,
    at a quarter of the cost (viser's setter casts every value through its type hints:
    0.11 ms a call on the loaded reference machine). `value` must already have the prop's
    type (arrays of its dtype) and be the caller's own: its message carries it. An array
    is kept as a copy, since viser's own setter writes a stored array in place. Skipped
    when equal to what the handle holds. Private viser state, as `move`."""
    impl = handle._impl
    if impl.removed:  # as viser's setter refuses
        return
    if _same(getattr(impl.props, name), value):
        return
    setattr(impl.props, name, value.copy() if isinstance(value, np.ndarray) else value)
    handle._queue_update(name, value)


def _same(old: object, new: object) -> bool:
    if isinstance(new, np.ndarray) or isinstance(old, np.ndarray):
        return (
            isinstance(old, np.ndarray)
            and isinstance(new, np.ndarray)
            and old.dtype == new.dtype
            and old.shape == new.shape
            and not _differ_midway(old, new)
            and np.array_equal(old, new, equal_nan=old.dtype.kind in "fc")  # a gap is a gap
        )
    if isinstance(new, tuple) and new and isinstance(new[0], np.ndarray):
        return isinstance(old, tuple) and len(old) == len(new) and all(map(_same, old, new))
    return old == new


def _differ_midway(old: np.ndarray, new: np.ndarray) -> bool:
    """Whether the middle entries of two arrays of one shape differ (NaN in either: not
    known): a plot's data that moved on differs there, found without comparing it all."""
    if old.size == 0:
        return False
    a, b = old.flat[old.size // 2], new.flat[new.size // 2]
    return bool(a != b) and a == a and b == b


def ellipsoid_axes(var_n: Sequence[float], n_sigma: float = 3.0) -> tuple[float, ...]:
    """Semi-axes along {N}'s x, y and z of the n-sigma ellipsoid of a position covariance
    with these variances on its diagonal: the estimate's is diagonal (diagonal P0 and R,
    per-axis Q: eq. 3-8), and the console draws the diagonal of every tracker's."""
    return tuple(n_sigma * math.sqrt(max(v, 1e-6)) for v in var_n)


def changed(old: object, new: object, tol: float) -> bool:
    """Whether `new` differs from the value `old` a handle holds by more than `tol`
    (cheaper than a setter's own check, which matters at 30 Hz times many sessions)."""
    if np.shape(old) != np.shape(new):
        return True
    a, b = np.ravel(old).tolist(), np.ravel(new).tolist()  # floats: a fifth of numpy's time
    return max(map(abs, map(operator.sub, a, b)), default=0.0) > tol


def water_gradient(height: int = 128) -> np.ndarray:
    """(height, 2, 3) background image: lit water above, dark water below."""
    top, bottom = np.array([16, 58, 78]), np.array(WATER_COLOR) * 0.5
    w = np.linspace(0.0, 1.0, height)[:, None]
    column = ((1.0 - w) * top + w * bottom).astype(np.uint8)
    return np.repeat(column[:, None, :], 2, axis=1)


def circle_segments(n: int = 96) -> np.ndarray:
    """(n, 2, 3) segments of the unit circle in the horizontal plane."""
    a = np.linspace(0.0, 2.0 * np.pi, n + 1)
    ring = np.stack((np.cos(a), np.sin(a), np.zeros_like(a)), axis=1)
    return np.stack((ring[:-1], ring[1:]), axis=1).astype(np.float32)


def frustum_segments(cp: CameraParams) -> np.ndarray:
    """(8, 2, 3) edges of the camera's view in {B}: four rays from the lens to the corners
    at the visibility range, and the far rectangle."""
    h, v = (math.tan(math.radians(a) / 2.0) for a in cp.fov_deg)
    corners = np.array([[1.0, sy * h, sz * v] for sy, sz in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
    corners *= cp.visibility_m / np.linalg.norm(corners, axis=1, keepdims=True)
    rays = [(np.zeros(3), c) for c in corners]
    rim = [(corners[i], corners[(i + 1) % 4]) for i in range(4)]
    return np.array(rays + rim, np.float32)


class SceneView:
    """One session's scene on a viser `SceneApi` (a client's or the shared one)."""

    def __init__(
        self,
        scene: viser.SceneApi,
        submit: Callable[[SessionCommand], None],
        params: SimParams,
    ) -> None:
        self.scene = scene
        self._submit = submit
        self._dragging: set[str] = set()
        self._diver_wxyz = np.array([1.0, 0.0, 0.0, 0.0])
        self._diver_v: list[float] | None = None  # the velocity _diver_wxyz was drawn for
        self._path_heading: float | None = None  # the heading of {T} the path was drawn at
        self._params: SimParams | None = None  # the params last drawn
        self.labels: dict[str, SceneLabel] = {}  # by the node they name
        self.label_choice = LABEL_CHOICES[0]
        self._merged: set[str] = set()  # labels said by another one nearby
        scene.set_up_direction("-z")
        self._add_environment()
        self._add_bodies()
        self._add_guidance()
        self._add_handles(params)
        self.show_handles(True)

    # -- building ------------------------------------------------------------------------

    def _add_environment(self) -> None:
        s, size = self.scene, 2 * AREA_HALF_WIDTH_M
        # Viser's default lights without shadows and no environment map: in the water's fog
        # they look the same, and a browser without a GPU (software WebGL) draws about 1.5
        # times the frames (bench/bench_client_fps.py), so it keeps up with the scene and
        # answers a click sooner.
        s.configure_environment_map(None, environment_intensity=0.0)
        s.configure_default_lights(True, cast_shadow=False)
        s.configure_fog(35.0, 150.0, color=WATER_COLOR)
        s.set_background_image(water_gradient(), format="png")
        s.add_grid(
            "/seabed",
            size,
            size,
            plane="xy",
            position=(0.0, 0.0, SEABED_DEPTH_M),
            cell_size=1.0,
            section_size=10.0,
            cell_color=(28, 52, 60),
            section_color=(52, 92, 104),
            plane_color=(24, 44, 50),
            plane_opacity=0.9,
            shadow_opacity=0.0,  # no shadows are cast (above)
        )
        s.add_frame("/ned", axes_length=2.0, axes_radius=0.06, origin_radius=0.12)
        self._label("/ned", "N-E-D origin", (0.0, 0.6, -0.8))

    def _label(
        self, parent: str, text: str, offset: tuple[float, float, float], main: bool = False
    ) -> viser.LabelHandle:
        """A label beside `parent`, at `offset` (NED, m) on a thin leader line, so it never
        sits on what it names. `main` labels stay shown when labels are decluttered."""
        label = self.scene.add_label(
            f"{parent}/label",
            text,
            position=offset,
            anchor="bottom-left",
            font_screen_scale=0.75,
        )
        leader = self.scene.add_line_segments(
            f"{parent}/leader",
            np.array([[(0.0, 0.0, 0.0), offset]], np.float32),
            LEADER_COLOR,
            thickness=1.0,
            thickness_units="screen",
        )
        self.labels[parent] = SceneLabel(label, leader, main)
        return label

    def _cloud(self, name: str, color: Color, size: float) -> viser.PointCloudHandle:
        empty = np.zeros((1, 3), np.float32)
        return self.scene.add_point_cloud(
            name, empty, color, point_size=size, point_shape="circle", precision="float32"
        )

    def _add_bodies(self) -> None:
        s = self.scene
        # A moving frame that does not turn (the label and range ring stay upright) holds
        # the turning body: a pose and an orientation a frame, where a body beside a tag
        # would need a third message.
        self.auv = s.add_frame("/auv", show_axes=False)
        self.auv_body = s.add_frame(
            "/auv/body", axes_length=1.4, axes_radius=0.04, origin_radius=0.05
        )
        self._add_model(
            "/auv/body/model", "bluerov2_heavy.glb", (0.46, 0.58, 0.25), AUV_COLOR, AUV_SCALE
        )
        self.auv_label = self._label("/auv", "AUV", (0.0, 1.0, -1.8), main=True)
        self.diver = s.add_frame("/diver", show_axes=False)
        self.diver_body = s.add_frame("/diver/body", show_axes=False)
        self._add_model("/diver/body/model", "diver.glb", (1.8, 0.58, 0.5), DIVER_COLOR)
        self._label("/diver", "diver", (0.0, 1.0, -1.8), main=True)
        self.site = s.add_frame("/site", show_axes=False)
        self._add_model("/site/model", "site_marker.glb", (0.8, 0.8, 1.6), SITE_COLOR, 1.5)
        self._label("/site", "mission site", (0.0, 1.2, -3.4), main=True)

    def _add_model(
        self,
        name: str,
        asset: str,
        size: tuple[float, float, float],
        color: Color,
        scale: float = MODEL_SCALE,
    ) -> None:
        data = asset_bytes(asset)
        if data is not None:
            self.scene.add_glb(name, data, scale=scale)
        else:
            self.scene.add_box(name, color, tuple(scale * x for x in size))

    def _add_guidance(self) -> None:
        s = self.scene
        self.diver_hat = s.add_frame("/diver_hat", show_axes=False)
        s.add_icosphere("/diver_hat/marker", 0.15, ESTIMATE_COLOR)
        self.ellipsoid = s.add_icosphere(
            "/diver_hat/ellipsoid",
            1.0,
            ESTIMATE_COLOR,
            opacity=0.22,
            cast_shadow=False,
            receive_shadow=False,
        )
        self.path = s.add_line_segments(
            "/diver_hat/path",
            circle_segments(),
            P_D_COLOR,
            thickness=2.5,
            thickness_units="screen",
        )
        self._label("/diver_hat", "diver estimate", (0.0, -1.6, 1.2))
        self.p_d = s.add_icosphere("/p_d", 0.22, P_D_COLOR)
        self.p_d_label = self._label("/p_d", "p_d(γ)", (0.0, 0.7, -0.9))
        self.p_d_site = s.add_icosphere("/p_d_site", 0.18, P_D_SITE_COLOR)
        self.p_d_site_label = self._label("/p_d_site", "p_d(γ_d)", (0.0, 0.7, 1.7))  # below p_d(γ)
        self.fixes = self._cloud("/fixes", FIX_COLOR, 0.07)
        self.transponders = self._cloud("/lbl_transponders", SENSOR_COLOR, 0.5)
        self.frustum = s.add_line_segments(
            "/auv/body/camera", frustum_segments(CameraParams()), SENSOR_COLOR, thickness=1.5,
            thickness_units="screen",
        )  # fmt: skip
        self.range_ring = s.add_line_segments(
            "/auv/range_ring", circle_segments(), SENSOR_COLOR, thickness=1.5,
            thickness_units="screen",
        )  # fmt: skip
        self.trail_auv = self._cloud("/trail/auv", AUV_COLOR, 0.04)
        self.trail_diver = self._cloud("/trail/diver", DIVER_COLOR, 0.04)
        self.current = s.add_frame("/current", show_axes=False)
        self.current_arrows = s.add_arrows(
            "/current/arrows",
            np.zeros((2, 2, 3), np.float32),
            np.array([CURRENT_COLOR, CURRENT_HAT_COLOR]),
            shaft_radius=0.06,
            head_radius=0.18,
            head_length=0.4,
        )
        self.current_label = self.scene.add_label(
            "/current/label", "current", anchor="bottom-left", font_screen_scale=0.75
        )
        self.labels["/current"] = SceneLabel(self.current_label, None, False)

    def _add_handles(self, params: SimParams) -> None:
        """Drag gizmos beside the diver and the site, each on a leader line to what it
        drags (not hiding it)."""
        self.handles: dict[str, viser.TransformControlsHandle] = {}
        for name in HANDLE_OFFSET_M:
            handle = self.scene.add_transform_controls(
                f"/handles/{name}",
                scale=HANDLE_SIZE_PX,
                fixed=True,
                disable_rotations=True,
                depth_test=False,
                opacity=0.85,
            )
            handle.on_update(self._drag_callback(name))
            self.handles[name] = handle
            self.scene.add_line_segments(
                f"/handles/{name}/leader",
                np.array([[(0.0, 0.0, 0.0), np.negative(HANDLE_OFFSET_M[name])]], np.float32),
                LEADER_COLOR,
                thickness=1.0,
                thickness_units="screen",
            )
        self._place_handles({"diver": params.diver.p0_n, "site": params.guidance.site_n})

    def _place_handles(self, targets: dict[str, object]) -> None:
        for name, handle in self.handles.items():
            if name not in self._dragging:
                move(handle, np.asarray(targets[name], float) + HANDLE_OFFSET_M[name])

    def _drag_callback(self, name: str) -> Callable[[viser.TransformControlsEvent], None]:
        def on_drag(event: viser.TransformControlsEvent) -> None:
            if event.phase == "start":
                self._dragging.add(name)
            elif event.phase == "end":
                self._dragging.discard(name)
            position = event.target.position
            valid = clamp_position(position) is not None  # three finite numbers
            offset = HANDLE_OFFSET_M[name]
            p = clamp_position(np.asarray(position, float) - offset) if valid else None
            if p is None:
                return
            if name == "diver":
                self._submit(cmd.MoveDiver(p))
            else:
                self._submit(ChangeParams({"guidance.site_n": p}))

        return on_drag

    # -- updating ------------------------------------------------------------------------

    def show_labels(self, choice: str) -> None:
        """All labels, only the main ones (AUV, diver, site), or none."""
        self.label_choice = choice
        for name, label in self.labels.items():
            visible = choice == "All" or (choice == "Main" and label.main)
            label.show(visible and self._not_crowded(name))

    def _not_crowded(self, name: str) -> bool:
        """A point sitting on another one is not labelled apart (the other's label names
        both)."""
        return name not in self._merged

    def _declutter(self, o: Outputs) -> None:
        """Labels of points closer than LABELS_MERGE_M merge: the AUV on p_d(γ) reads
        "AUV · on p_d(γ)", p_d(γ) on p_d(γ_d) "p_d(γ) ≈ p_d(γ_d)"; in R2 the goal is named so."""
        goal = "p_d(γ_d)" if o.position_mode is PositionMode.FOLLOW else "R2 goal"
        auv, on_path, at_site = o.auv_p.tolist(), o.p_d.tolist(), o.p_d_site.tolist()
        near = {
            "/p_d": math.dist(auv, on_path) < LABELS_MERGE_M,
            "/p_d_site": math.dist(on_path, at_site) < LABELS_MERGE_M,
        }
        p_d = f"p_d(γ) ≈ {goal}" if near["/p_d_site"] else "p_d(γ)"
        texts = (
            (self.auv_label, f"AUV · on {p_d}" if near["/p_d"] else "AUV"),
            (self.p_d_label, p_d),
            (self.p_d_site_label, goal),
        )
        for label, text in texts:
            if label.text != text:
                label.text = text
        merged = {name for name, close in near.items() if close}
        if merged != self._merged:
            self._merged = merged
            self.show_labels(self.label_choice)

    def show_handles(self, visible: bool) -> None:
        for handle in self.handles.values():
            handle.visible = visible

    def update_fast(self, o: Outputs) -> None:
        """Poses that move every frame, and what the params draw as soon as they change."""
        if o.params is not self._params:
            self._params = o.params
            a, b = path_axes(o.params.guidance)
            self.path.scale = (a, b, 1.0)
            self.site.position = o.params.guidance.site_n
            self._draw_sensors(o.params)
        if o.target_heading != self._path_heading:  # {T} turning with the diver
            self._path_heading = o.target_heading
            turn(self.path, rot_to_quat(rot_z(o.target_heading)))
        move(self.auv, o.auv_p)
        turn(self.auv_body, o.q_nb)
        move(self.diver, o.diver_p)
        diver_v = o.diver_v.tolist()
        if diver_v != self._diver_v:  # a diver swimming straight keeps its orientation
            self._diver_v = diver_v
            wxyz = heading_quaternion(o.diver_v, self._diver_wxyz)
            if changed(self._diver_wxyz, wxyz, 1e-4):
                turn(self.diver_body, wxyz)
                self._diver_wxyz = wxyz
        move(self.diver_hat, o.diver_p_hat)
        move(self.p_d, o.p_d)

    def _draw_sensors(self, params: SimParams) -> None:
        """The selected localisation's geometry: LBL transponders, the camera's frustum,
        the range ring (sized in update_slow)."""
        sp = params.sensors
        lbl = sp.localisation is Localisation.LBL
        self.transponders.visible = lbl
        if lbl:
            self.transponders.points = np.array(sp.lbl.beacons_n, np.float32)
        self.frustum.visible = sp.localisation is Localisation.VISUAL
        if self.frustum.visible:
            self.frustum.points = frustum_segments(sp.camera)
        self.range_ring.visible = False

    def update_slow(self, o: Outputs) -> None:
        """What changes slowly: p_d(gamma_d), uncertainty, current, drag handles."""
        event = o.last_event  # range-only: the ring of the last modem range round the AUV
        ranged = event is not None and event.z_n is None and event.measurement is not None
        self.range_ring.visible = ranged
        if ranged:
            r = float(event.measurement.z[0])
            assign(self.range_ring, "scale", (r, r, 1.0))
        move(self.p_d_site, o.p_d_site)
        axes = ellipsoid_axes(o.diver_var[:3].tolist())
        if changed(self.ellipsoid.scale, axes, 1e-3):
            assign(self.ellipsoid, "scale", axes)
        self._update_current(o)
        self._place_handles({"diver": o.diver_p, "site": o.params.guidance.site_n})
        self._declutter(o)

    def _update_current(self, o: Outputs) -> None:
        x, y, z = o.auv_p.tolist()
        move(self.current, (x, y, z - CURRENT_ANCHOR_ABOVE_M))
        tips = CURRENT_ARROW_M_PER_MPS * np.array([o.current, o.current_hat])
        arrows = np.stack((np.zeros_like(tips), tips), axis=1).astype(np.float32)
        if changed(self.current_arrows.points, arrows, 5e-3):
            assign(self.current_arrows, "points", arrows)
        move(self.current_label, tips[0])
        text = f"current {math.hypot(*o.current.tolist()):.2f} m/s"
        if self.current_label.text != text:
            self.current_label.text = text

    def update_history(self, log: Log, fixes: Sequence[tuple[float, np.ndarray]], t: float) -> None:
        """Trails (from the log's last rows) and USBL fixes at sim time t, fading with age."""
        rows = recent_rows(log, TRAIL_COLUMNS, TRAIL_S, TRAIL_POINTS)
        fix_times = np.array([f[0] for f in fixes])
        fix_points = np.array([f[1] for f in fixes]).reshape(-1, 3)
        for cloud, times, points, color, fade_s in (
            (self.fixes, fix_times, fix_points, FIX_COLOR, FIX_FADE_S),
            (self.trail_auv, rows[:, 0], rows[:, 1:4], AUV_COLOR, TRAIL_S),
            (self.trail_diver, rows[:, 0], rows[:, 4:7], DIVER_COLOR, TRAIL_S),
        ):
            shown, colors = faded(times, points, t, fade_s, color)
            cloud.visible = len(shown) > 0
            if len(shown):
                assign(cloud, "points", shown)
                assign(cloud, "colors", colors)
