"""Scene geometry: the 3-sigma ellipsoid, the diver's heading, fading history, and the
fallback shapes when a mesh file is missing."""

from __future__ import annotations

import numpy as np
import pytest
from console_testing import VirtualClock, offline_view

import console.scene as scene
from sim.frames import quat_to_rot


def test_ellipsoid_axes_are_three_sigma_along_the_covariance_eigenvectors() -> None:
    R = quat_to_rot(np.array([np.cos(0.4), 0.0, 0.0, np.sin(0.4)]))  # yaw 0.8 rad
    sigmas = np.array([0.2, 0.5, 1.5])
    P = R @ np.diag(sigmas**2) @ R.T
    wxyz, axes = scene.ellipsoid_pose(P)
    R_e = quat_to_rot(wxyz)
    np.testing.assert_allclose(R_e @ np.diag((axes / 3) ** 2) @ R_e.T, P, atol=1e-12)
    np.testing.assert_allclose(sorted(axes), 3 * sigmas)
    assert np.linalg.det(R_e) == pytest.approx(1.0)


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


def test_missing_meshes_fall_back_to_boxes(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(scene, "asset_bytes", lambda name: None)
    with offline_view() as view:
        VirtualClock().run(view, 0.3)
        node = view.scene.scene.get_handle_by_name("/auv/model")
        assert type(node).__name__ == "BoxHandle"
        assert view.session.state.t > 0.2  # and the console runs
