"""Generate the console's 3D assets in static/ (deterministic; numpy + trimesh).

Run ``python tools/make_assets.py`` from the repository root. It writes:

- ``static/bluerov2_heavy.glb``: BlueROV2 Heavy-like vehicle, ~0.46 x 0.58 x 0.25 m.
- ``static/diver.glb``: scuba diver swimming horizontally, ~1.8 m long including fins.
- ``static/site_marker.glb``: red flag on a pole marking the mission site, ~1.5 m tall.

Every mesh is in its body frame x forward, y starboard (right), z DOWN (FRD), so "up" is
-z; the console draws the world in NED with ``set_up_direction("-z")``. Origins: the vehicle at
its centre, the diver on the body axis at mid-length, the marker at the foot of its pole.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import trimesh
from trimesh.visual.material import PBRMaterial

STATIC = Path(__file__).resolve().parent.parent / "static"

# Colour name -> RGBA in 0..255 (becomes the glTF material's baseColorFactor).
COLORS: dict[str, tuple[int, int, int, int]] = {
    "frame": (32, 32, 38, 255),
    "foam": (10, 60, 175, 255),
    "tube": (228, 232, 238, 255),
    "cap": (160, 165, 172, 255),
    "thruster": (128, 132, 138, 255),
    "hub": (55, 55, 60, 255),
    "dome": (255, 95, 0, 255),
    "light": (255, 245, 200, 255),
    "suit": (28, 28, 32, 255),
    "tank": (255, 210, 0, 255),
    "valve": (190, 190, 195, 255),
    "mask": (60, 200, 235, 255),
    "glove": (255, 110, 20, 255),
    "fin": (255, 220, 0, 255),
    "bcd": (200, 30, 40, 255),
    "flag": (225, 20, 30, 255),
    "pole": (210, 210, 215, 255),
}

Parts = dict[str, list[trimesh.Trimesh]]
Point = tuple[float, float, float]


def box(center: Point, extents: Point) -> trimesh.Trimesh:
    """Axis-aligned box."""
    return trimesh.creation.box(
        extents=extents, transform=trimesh.transformations.translation_matrix(center)
    )


def rod(p0: Point, p1: Point, radius: float, sections: int = 20) -> trimesh.Trimesh:
    """Solid cylinder from p0 to p1."""
    return trimesh.creation.cylinder(radius=radius, segment=[p0, p1], sections=sections)


def duct(p0: Point, p1: Point, r_out: float, r_in: float) -> trimesh.Trimesh:
    """Hollow cylinder (thruster duct) from p0 to p1."""
    return trimesh.creation.annulus(r_min=r_in, r_max=r_out, segment=[p0, p1], sections=24)


def ellipsoid(center: Point, radii: Point, subdivisions: int = 2) -> trimesh.Trimesh:
    """Ellipsoid with semi-axes ``radii`` along x, y, z."""
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    sphere.vertices = sphere.vertices * np.asarray(radii) + np.asarray(center)
    return sphere


def hull(points: np.ndarray) -> trimesh.Trimesh:
    """Convex hull of a point set (plates, domes, tapered shapes)."""
    return trimesh.convex.convex_hull(np.asarray(points, dtype=float))


def plate(
    outline: list[tuple[float, float]], axis: int, offset: float, thick: float
) -> trimesh.Trimesh:
    """Convex plate: a 2-D outline in the plane normal to ``axis``, extruded by ``thick``."""
    points = []
    for u, v in outline:
        for w in (offset - thick / 2, offset + thick / 2):
            p = [u, v]
            p.insert(axis, w)
            points.append(p)
    return hull(np.array(points))


def scene_from_parts(parts: Parts) -> trimesh.Scene:
    """One mesh and one matte PBR material per colour."""
    scene = trimesh.Scene()
    for color, meshes in parts.items():
        mesh = trimesh.util.concatenate(meshes)
        material = PBRMaterial(
            name=color,
            baseColorFactor=COLORS[color],
            metallicFactor=0.1,
            roughnessFactor=0.6,
            doubleSided=True,
        )
        mesh.visual = trimesh.visual.TextureVisuals(material=material)
        scene.add_geometry(mesh, node_name=color, geom_name=color)
    return scene


def add(parts: Parts, color: str, *meshes: trimesh.Trimesh) -> None:
    """File meshes under a colour."""
    parts.setdefault(color, []).extend(meshes)


# --- BlueROV2 Heavy --------------------------------------------------------------------------
# FRD: x forward, y starboard, z down; the top of the vehicle is at z = -0.125.


# Side panel pieces as (x, z) outlines: rails, chamfered end posts and a middle post, which
# leave the two big openings of the real panel.
FRONT_POST = [
    (0.19, -0.125),
    (0.23, -0.10),
    (0.23, 0.10),
    (0.20, 0.125),
    (0.17, 0.125),
    (0.17, -0.125),
]
PANEL_PIECES: list[list[tuple[float, float]]] = [
    [(-0.19, -0.125), (0.19, -0.125), (0.19, -0.095), (-0.19, -0.095)],
    [(-0.20, 0.125), (0.20, 0.125), (0.20, 0.095), (-0.20, 0.095)],
    FRONT_POST,
    [(-x, z) for x, z in FRONT_POST],
    [(-0.02, -0.125), (0.02, -0.125), (0.03, 0.125), (-0.03, 0.125)],
]


def rov_frame(parts: Parts) -> None:
    """Two open side panels, cross bars, a skid plate and the vertical-thruster wings."""
    for side in (-1.0, 1.0):
        for outline in PANEL_PIECES:
            add(parts, "frame", plate(outline, axis=1, offset=side * 0.16, thick=0.012))
        for x in (-0.13, 0.13):
            add(parts, "frame", box((x, side * 0.205, -0.07), (0.06, 0.09, 0.012)))
    for x in (-0.21, 0.21):
        for z in (-0.11, 0.11):
            add(parts, "frame", box((x, 0.0, z), (0.02, 0.31, 0.015)))
    add(parts, "frame", box((0.0, 0.0, 0.118), (0.34, 0.12, 0.01)))


def rov_hull(parts: Parts) -> None:
    """Electronics tube on top (orange camera dome at the bow), battery tube below, foam."""
    add(parts, "tube", rod((-0.16, 0.0, -0.055), (0.16, 0.0, -0.055), 0.057, 32))
    add(parts, "cap", rod((-0.19, 0.0, -0.055), (-0.16, 0.0, -0.055), 0.06, 32))
    dome = ellipsoid((0.16, 0.0, -0.055), (0.055, 0.055, 0.055), subdivisions=3)
    add(parts, "dome", hull(dome.vertices[dome.vertices[:, 0] >= 0.16]))
    add(parts, "hub", rod((0.19, 0.0, -0.055), (0.22, 0.0, -0.055), 0.018))
    add(parts, "tube", rod((-0.13, 0.0, 0.06), (0.13, 0.0, 0.06), 0.043, 28))
    for x0, x1 in ((-0.145, -0.13), (0.13, 0.145)):
        add(parts, "cap", rod((x0, 0.0, 0.06), (x1, 0.0, 0.06), 0.046, 28))
    for side in (-1.0, 1.0):
        add(parts, "foam", box((0.0, side * 0.1, -0.1), (0.40, 0.10, 0.05)))
        add(parts, "light", rod((0.2, side * 0.1, 0.0), (0.225, side * 0.1, 0.0), 0.02))


def thruster(parts: Parts, center: Point, axis: Point) -> None:
    """T200-like thruster: duct plus motor hub, along unit vector ``axis``."""
    c, a = np.asarray(center), np.asarray(axis) / np.linalg.norm(axis)
    p0, p1 = tuple(c - 0.03 * a), tuple(c + 0.03 * a)
    add(parts, "thruster", duct(p0, p1, 0.045, 0.04))
    add(parts, "hub", rod(tuple(c - 0.035 * a), tuple(c + 0.02 * a), 0.017))


def bluerov2_heavy() -> trimesh.Scene:
    parts: Parts = {}
    rov_frame(parts)
    rov_hull(parts)
    s = np.sqrt(0.5)
    for x in (-1.0, 1.0):
        for y in (-1.0, 1.0):
            # Horizontal vectored thrusters at 45 deg in the lower corners.
            thruster(parts, (x * 0.15, y * 0.095, 0.045), (x * s, -y * s, 0.0))
            # Vertical thrusters on the wings outboard of the side panels.
            thruster(parts, (x * 0.13, y * 0.24, -0.07), (0.0, 0.0, 1.0))
    return scene_from_parts(parts)


# --- Diver -----------------------------------------------------------------------------------
# FRD: head at +x, back (and tank) at -z (up), belly at +z.


def limb(parts: Parts, color: str, points: list[Point], radius: float) -> None:
    """Chain of rods with ball joints through ``points``."""
    for p0, p1 in itertools.pairwise(points):
        add(parts, color, rod(p0, p1, radius, 16))
    for p in points:
        add(parts, color, ellipsoid(p, (radius, radius, radius), subdivisions=1))


def diver_body(parts: Parts) -> None:
    """Head with mask and regulator, torso with red BCD, yellow tank on the back (-z)."""
    add(parts, "suit", ellipsoid((0.80, 0.0, 0.01), (0.11, 0.095, 0.10)))
    add(parts, "mask", box((0.885, 0.0, 0.035), (0.04, 0.13, 0.06)))
    add(parts, "valve", rod((0.87, 0.0, 0.08), (0.84, 0.0, 0.13), 0.022))
    add(parts, "suit", rod((0.62, 0.0, 0.0), (0.72, 0.0, 0.0), 0.055))
    add(parts, "suit", ellipsoid((0.36, 0.0, 0.0), (0.29, 0.18, 0.12)))
    add(parts, "bcd", ellipsoid((0.42, 0.0, -0.01), (0.2, 0.19, 0.13)))
    add(parts, "suit", ellipsoid((0.08, 0.0, 0.0), (0.13, 0.15, 0.10)))
    add(parts, "tank", rod((0.12, 0.0, -0.19), (0.60, 0.0, -0.19), 0.085, 24))
    for x in (0.12, 0.60):
        add(parts, "tank", ellipsoid((x, 0.0, -0.19), (0.05, 0.085, 0.085)))
    add(parts, "valve", rod((0.64, 0.0, -0.19), (0.70, 0.0, -0.19), 0.025))


def diver_limbs(parts: Parts) -> None:
    """Arms folded under the chest, legs in a flutter kick, long yellow fins."""
    for side in (-1.0, 1.0):
        hand = (0.62, side * 0.12, 0.17)
        elbow = (0.42, side * 0.25, 0.12)
        limb(parts, "suit", [(0.56, side * 0.19, 0.0), elbow, hand], 0.042)
        add(parts, "glove", ellipsoid(hand, (0.06, 0.04, 0.045)))
        kick = side * 0.05  # one leg up, one down
        knee = (-0.22, side * 0.12, 0.02 + kick)
        ankle = (-0.48, side * 0.11, kick)
        limb(parts, "suit", [(0.02, side * 0.09, 0.0), knee], 0.07)
        limb(parts, "suit", [knee, ankle], 0.052)
        x0, x1, y = ankle[0] + 0.04, -0.90, ankle[1]
        outline = [(x0, y - 0.055), (x0, y + 0.055), (x1, y + 0.11), (x1, y - 0.11)]
        add(parts, "fin", plate(outline, axis=2, offset=ankle[2] + 0.02, thick=0.025))


def diver() -> trimesh.Scene:
    parts: Parts = {}
    diver_body(parts)
    diver_limbs(parts)
    return scene_from_parts(parts)


# --- Mission site marker ---------------------------------------------------------------------


def site_marker() -> trimesh.Scene:
    """A red pennant on a white pole, standing on a red ring; up is -z."""
    parts: Parts = {}
    add(parts, "pole", rod((0.0, 0.0, 0.0), (0.0, 0.0, -1.5), 0.02))
    add(
        parts,
        "flag",
        plate([(0.0, -1.5), (0.0, -1.1), (0.55, -1.3)], axis=1, offset=0.0, thick=0.02),
    )
    add(parts, "flag", duct((0.0, 0.0, 0.0), (0.0, 0.0, -0.04), 0.35, 0.28))
    add(parts, "flag", ellipsoid((0.0, 0.0, -1.52), (0.04, 0.04, 0.04)))
    return scene_from_parts(parts)


def main() -> None:
    STATIC.mkdir(exist_ok=True)
    assets = {
        "bluerov2_heavy.glb": bluerov2_heavy(),
        "diver.glb": diver(),
        "site_marker.glb": site_marker(),
    }
    for filename, scene in assets.items():
        path = STATIC / filename
        path.write_bytes(scene.export(file_type="glb"))
        print(
            f"{path.relative_to(STATIC.parent)}: {path.stat().st_size} B, "
            f"extents {np.round(scene.extents, 3).tolist()} m"
        )


if __name__ == "__main__":
    main()
