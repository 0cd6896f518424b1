"""Scene meshes for the simulator, built from axis-aligned boxes, world frame W (z up,
metres), each triangle with a reflectivity in [0, 1] (also stored as the gray vertex
colour, so scene.ply shows it).

- ``room``: a furnished 6 × 5 × 2.7 m room, x ∈ [−3, 3], y ∈ [−2.5, 2.5], floor z = 0.
- ``hallway``: a 60 × 2.2 × 2.7 m corridor, x ∈ [0, 60], y ∈ [−1.1, 1.1], with door
  recesses, windows (holes: rays miss) and dark floor tiles (too dark to return depth).
- ``suite``: the room with its door open onto a 12 × 2.2 m corridor outside its −x wall,
  x ∈ [−5.3, −3.1], y ∈ [−7, 5], built like the hallway (door recesses, a window).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import open3d as o3d

# one unit cube's vertices and outward-wound triangles (open3d's create_box)
_UNIT = o3d.geometry.TriangleMesh.create_box(1.0, 1.0, 1.0)
_UNIT_V = np.asarray(_UNIT.vertices)
_UNIT_T = np.asarray(_UNIT.triangles)

HALLWAY_LENGTH_M = 60.0
HALLWAY_HALF_WIDTH_M = 1.1
CEILING_M = 2.7
ROOM_HALF_X_M = 3.0
ROOM_HALF_Y_M = 2.5


@dataclass
class Scene:
    """A triangle mesh (world frame, metres) with a reflectivity per triangle."""

    name: str
    mesh: o3d.geometry.TriangleMesh
    reflectivity: np.ndarray          # (n_triangles,) in [0, 1]

    @cached_property
    def raycaster(self) -> o3d.t.geometry.RaycastingScene:
        rc = o3d.t.geometry.RaycastingScene()
        rc.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(self.mesh))
        return rc


@dataclass
class Builder:
    """A scene as axis-aligned boxes (world frame, m), each with a reflectivity."""

    boxes: list[tuple[np.ndarray, np.ndarray, float]] = field(default_factory=list)

    def box(self, lo, hi, reflectivity: float) -> None:
        lo, hi = np.minimum(lo, hi).astype(float), np.maximum(lo, hi).astype(float)
        self.boxes.append((lo, hi, reflectivity))

    def place(self, other: "Builder", quarter_turns: int, offset) -> None:
        """Add ``other``'s boxes turned by quarter_turns × 90° about z, then shifted by ``offset``."""
        c, s = [(1, 0), (0, 1), (-1, 0), (0, -1)][quarter_turns % 4]
        rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=float)
        for lo, hi, r in other.boxes:
            a, b = rot @ lo + offset, rot @ hi + offset
            self.box(a, b, r)

    def build(self, name: str) -> Scene:
        verts = np.concatenate([lo + _UNIT_V * (hi - lo) for lo, hi, _ in self.boxes])
        tris = np.concatenate([_UNIT_T + 8 * k for k in range(len(self.boxes))])
        per_box = np.array([r for _, _, r in self.boxes], dtype=np.float64)
        mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(verts), o3d.utility.Vector3iVector(tris))
        mesh.vertex_colors = o3d.utility.Vector3dVector(np.repeat(per_box, 8)[:, None].repeat(3, axis=1))
        mesh.compute_triangle_normals()
        return Scene(name, mesh, np.repeat(per_box, len(_UNIT_T)))


def _chair(b: Builder, x: float, y: float, back: str) -> None:
    """A chair centred at (x, y): seat 0.45 m square at 0.47 m, legs, backrest on side
    ``back`` ('+x', '-x', '+y', '-y')."""
    h, s, leg = 0.47, 0.225, 0.02
    b.box((x - s, y - s, h - 0.04), (x + s, y + s, h), 0.4)
    for dx in (-s + leg, s - leg):
        for dy in (-s + leg, s - leg):
            b.box((x + dx - leg, y + dy - leg, 0), (x + dx + leg, y + dy + leg, h - 0.04), 0.3)
    sign = 1.0 if back[0] == "+" else -1.0
    if back[1] == "x":
        b.box((x + sign * s, y - s, h), (x + sign * (s - 0.04), y + s, 0.9), 0.4)
    else:
        b.box((x - s, y + sign * s, h), (x + s, y + sign * (s - 0.04), 0.9), 0.4)


def room(door_open: bool = False) -> Scene:
    """The furnished room (workspace and flight scenarios); with ``door_open`` the door in
    its −x wall is an opening (y ∈ [−1.6, −0.7] m, 2.1 m high) instead of a closed panel."""
    return room_boxes(door_open).build("room")


def room_boxes(door_open: bool = False) -> Builder:
    """The furnished room's boxes: floor, ceiling and walls outside its interior
    (|x| ≤ ``ROOM_HALF_X_M``, |y| ≤ ``ROOM_HALF_Y_M``, 0 ≤ z ≤ ``CEILING_M``), the furniture inside."""
    b = Builder()
    X, Y, H, t = ROOM_HALF_X_M, ROOM_HALF_Y_M, CEILING_M, 0.1
    b.box((-X - t, -Y - t, -t), (X + t, Y + t, 0), 0.45)           # floor
    b.box((-X - t, -Y - t, H), (X + t, Y + t, H + t), 0.8)         # ceiling
    if door_open:                                                  # walls
        b.box((-X - t, -Y - t, 0), (-X, -1.6, H), 0.7)
        b.box((-X - t, -0.7, 0), (-X, Y + t, H), 0.7)
        b.box((-X - t, -1.6, 2.1), (-X, -0.7, H), 0.7)
    else:
        b.box((-X - t, -Y - t, 0), (-X, Y + t, H), 0.7)
    b.box((X, -Y - t, 0), (X + t, Y + t, H), 0.7)
    b.box((-X, -Y - t, 0), (X, -Y, H), 0.65)
    b.box((-X, Y, 0), (X, Y + t, H), 0.65)
    # table (top 1.6 × 0.9 m at 0.75 m) with four legs
    x0, x1, y0, y1 = -2.6, -1.0, 0.95, 1.85
    b.box((x0, y0, 0.72), (x1, y1, 0.75), 0.35)
    for lx in (x0 + 0.05, x1 - 0.1):
        for ly in (y0 + 0.05, y1 - 0.1):
            b.box((lx, ly, 0), (lx + 0.05, ly + 0.05, 0.72), 0.3)
    _chair(b, -1.8, 0.55, "-y")
    _chair(b, -1.8, 2.2, "+y")
    _chair(b, 0.8, 0.3, "+y")                                      # the rig's chair (workspace)
    # kitchen counter along the −y wall, wall cabinets above
    b.box((-2.5, -Y, 0), (0.5, -1.9, 0.9), 0.55)
    b.box((-2.5, -Y, 1.5), (0.5, -2.15, 2.2), 0.6)
    b.box((1.8, -Y, 0), (2.6, -2.0, 1.2), 0.5)                     # cabinet
    # open shelf against the +x wall: back, two sides, five boards
    b.box((2.98, -0.9, 0), (X, 0.3, 2.0), 0.5)
    for sy in (-0.9, 0.28):
        b.box((2.65, sy, 0), (2.98, sy + 0.02, 2.0), 0.45)
    for z in (0.05, 0.5, 0.95, 1.4, 1.98):
        b.box((2.65, -0.88, z - 0.02), (2.98, 0.28, z), 0.45)
    # door in the −x wall: frame proud of the wall, panel slightly recessed
    b.box((-X, -1.68, 0), (-X + 0.05, -1.6, 2.1), 0.6)
    b.box((-X, -0.7, 0), (-X + 0.05, -0.62, 2.1), 0.6)
    b.box((-X, -1.68, 2.1), (-X + 0.05, -0.62, 2.18), 0.6)
    if not door_open:
        b.box((-X, -1.6, 0), (-X + 0.02, -0.7, 2.1), 0.3)
    b.box((0.0, Y - 0.03, 1.2), (1.0, Y, 1.9), 0.2)                # picture on the +y wall
    return b


def _hallway_wall(b: Builder, side: float, doors: list[float], windows: list[float],
                  length: float = HALLWAY_LENGTH_M) -> None:
    """A wall along x at y = side·1.1 (side ±1), 0.35 m thick, with door recesses
    (0.9 × 2.1 m, 0.25 m deep) and window holes (1.2 m wide, 0.9–2.0 m) at the given
    centres."""
    face, back = side * HALLWAY_HALF_WIDTH_M, side * (HALLWAY_HALF_WIDTH_M + 0.35)
    openings = sorted([(c - 0.45, c + 0.45, 0.0, 2.1, "door") for c in doors]
                      + [(c - 0.6, c + 0.6, 0.9, 2.0, "window") for c in windows])
    x = 0.0
    for x0, x1, z0, z1, kind in openings:
        b.box((x, face, 0), (x0, back, CEILING_M), 0.6)
        if z0 > 0:
            b.box((x0, face, 0), (x1, back, z0), 0.6)
        b.box((x0, face, z1), (x1, back, CEILING_M), 0.6)
        if kind == "door":
            b.box((x0, side * (HALLWAY_HALF_WIDTH_M + 0.25), 0), (x1, back, z1), 0.4)
        x = x1
    b.box((x, face, 0), (length, back, CEILING_M), 0.6)


#: hallway features: door centres (alternating +y, −y), windows (−y wall), dark tiles
HALLWAY_DOORS = [5.0 + 7.0 * k for k in range(8)]
HALLWAY_WINDOWS = [8.5 + 7.0 * k for k in range(8)]
HALLWAY_TILES = [1.0 + 1.5 * k for k in range(39)]
TILE_HALF_M = 0.3
DARK_TILE_REFLECTIVITY = 0.002   # amplitude ≤ 2 even head-on at 1 m: below the threshold


def hallway() -> Scene:
    """The 60 m corridor (hallway scenario)."""
    b = Builder()
    L, W, H, t = HALLWAY_LENGTH_M, HALLWAY_HALF_WIDTH_M + 0.5, CEILING_M, 0.1
    b.box((-t, -W, -t), (L + t, W, 0), 0.45)                       # floor
    b.box((-t, -W, H), (L + t, W, H + t), 0.8)                     # ceiling
    b.box((-t, -W, 0), (0, W, H), 0.7)                             # end walls
    b.box((L, -W, 0), (L + t, W, H), 0.7)
    _hallway_wall(b, +1.0, HALLWAY_DOORS[0::2], [])
    _hallway_wall(b, -1.0, HALLWAY_DOORS[1::2], HALLWAY_WINDOWS)
    for x in HALLWAY_TILES:
        b.box((x - TILE_HALF_M, -TILE_HALF_M, 0), (x + TILE_HALF_M, TILE_HALF_M, 0.002), DARK_TILE_REFLECTIVITY)
    return b.build("hallway")


SUITE_CORRIDOR_M = 12.0


def suite() -> Scene:
    """The room with its door open onto a corridor (door-loop scenario): the corridor is
    built along its own x like the hallway — far wall with door recesses at 2.5, 5.85
    (opposite the room's door) and 10 m and a window at 8 m, floor, ceiling, end walls;
    the room's −x wall is its near wall where the room is, a 0.35 m wall beyond it — and
    turned +90° so that it runs along world y outside the room: local (x, y) ↦ world
    (−4.2 − y, x − 7)."""
    b = room_boxes(door_open=True)
    c = Builder()
    L, W, H, t = SUITE_CORRIDOR_M, HALLWAY_HALF_WIDTH_M, CEILING_M, 0.1
    c.box((-t, -W, -t), (L + t, W + 0.35, 0), 0.45)                 # floor
    c.box((-t, -W, H), (L + t, W + 0.35, H + t), 0.8)               # ceiling
    c.box((-t, -W, 0), (0, W + 0.35, H), 0.7)                       # end walls
    c.box((L, -W, 0), (L + t, W + 0.35, H), 0.7)
    _hallway_wall(c, +1.0, [2.5, 5.85, 10.0], [8.0], length=L)
    b.place(c, 1, np.array([-4.2, -7.0, 0.0]))
    # the corridor's near wall beyond the room (whose −x wall is the near wall along it)
    Y = 2.6
    b.box((-3.1 - 0.35, -7.0, 0), (-3.1, -Y, H), 0.6)
    b.box((-3.1 - 0.35, Y, 0), (-3.1, 5.0, H), 0.6)
    return b.build("suite")
