"""What a synthetic frame contains: roads, objects (vehicles, pedestrians), static clutter, lighting.

`random_world(rng)` lays out a plausible scene around the ego (ego on a lane at the origin, heading
+x along it); `World` can also be assembled by hand (tests build an object behind another this way).
Every renderable is a `Thing` made of oriented boxes (`Part`s): a car is a body and a cabin, a
pedestrian legs, torso and head, a tree a trunk and a crown. Ground-truth boxes of objects are their
outer bounding boxes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gaussianbev.runtime.geometry.bev_grid import BevGrid

from .roads import (
    Crosswalk,
    Road,
    arc_points,
    convex_window,
    drivable_mask,
    polygon_cells,
    sidewalk_mask,
    straight_points,
)

# Part materials: how the renderer paints the faces of a box.
BODY, CABIN, BUS, VAN, CARGO, PED, HEAD, BUILDING, POLE, TRUNK, CROWN, WALL = range(12)

VEHICLE_TYPES = {  # (length, width, height) ranges in metres, and how often each appears
    "car": (((3.8, 5.0), (1.7, 2.0), (1.4, 1.7)), 0.62),
    "van": (((4.6, 5.8), (1.9, 2.1), (1.9, 2.6)), 0.18),
    "truck": (((6.5, 10.0), (2.3, 2.55), (2.8, 3.8)), 0.12),
    "bus": (((10.0, 12.5), (2.5, 2.6), (3.0, 3.4)), 0.08),
}
# BGR in [0, 1]: white, black, greys, silver, red, blue, dark blue, green, yellow, orange, beige
CAR_COLORS = np.array([
    (0.92, 0.92, 0.92), (0.08, 0.08, 0.09), (0.35, 0.35, 0.36), (0.6, 0.6, 0.62), (0.75, 0.76, 0.78),
    (0.12, 0.12, 0.7), (0.7, 0.35, 0.12), (0.35, 0.15, 0.08), (0.2, 0.45, 0.15), (0.1, 0.75, 0.85),
    (0.1, 0.45, 0.9), (0.55, 0.7, 0.8),
])
CLOTHES = np.array([(0.15, 0.15, 0.15), (0.5, 0.3, 0.1), (0.2, 0.2, 0.6), (0.7, 0.7, 0.7), (0.1, 0.3, 0.1),
                    (0.6, 0.2, 0.5), (0.2, 0.5, 0.8), (0.05, 0.05, 0.3)])
SKIN = np.array([(0.55, 0.65, 0.85), (0.35, 0.45, 0.65), (0.2, 0.28, 0.4)])
EGO_FOOTPRINT = np.array([[-2.0, -1.6], [5.5, -1.6], [5.5, 1.6], [-2.0, 1.6]])  # ego + margin, kept free
OBJECT_RANGE = 72.0  # metres: vehicles and pedestrians are placed within this distance of the ego
PED_GROUPS_P = (0.1, 0.4, 0.5)  # no people / 1-9 groups / 6-20 groups in a frame
PED_GROUP_SIZE_P = (0.5, 0.3, 0.12, 0.08)  # groups of 1, 2, 3, 4 people (mean 1.8)


@dataclass
class Part:
    center: np.ndarray  # (3,) box centre, ego frame
    size: np.ndarray  # (3,) length (along yaw), width, height
    yaw: float
    material: int
    color: np.ndarray  # (3,) BGR in [0, 1]


@dataclass
class Thing:
    kind: str  # "vehicle", "pedestrian" or "static"
    parts: list[Part]
    box: np.ndarray  # (7,) x, y, z (bottom centre), length, width, height, yaw
    subclass: str = ""

    def footprint(self, grow: float = 0.0) -> np.ndarray:
        return box_corners_2d(self.box, grow)


@dataclass
class Look:
    """Lighting, palette and sensor of one frame."""

    sun: np.ndarray = field(default_factory=lambda: np.array([0.3, 0.4, 0.866]))  # unit vector to the sun
    sun_strength: float = 0.65
    ambient: float = 0.45
    shadow: float = 0.45  # darkening of the ground in shadows
    sky_zenith: np.ndarray = field(default_factory=lambda: np.array([0.75, 0.5, 0.3]))
    sky_horizon: np.ndarray = field(default_factory=lambda: np.array([0.9, 0.82, 0.75]))
    fog_distance: float = 400.0
    grass: np.ndarray = field(default_factory=lambda: np.array([0.2, 0.42, 0.3]))
    asphalt: np.ndarray = field(default_factory=lambda: np.array([0.33, 0.33, 0.34]))
    sidewalk: np.ndarray = field(default_factory=lambda: np.array([0.6, 0.62, 0.63]))
    paint: np.ndarray = field(default_factory=lambda: np.array([0.9, 0.9, 0.9]))
    yellow: np.ndarray = field(default_factory=lambda: np.array([0.15, 0.75, 0.9]))
    exposure: float = 1.0
    camera_gain: np.ndarray = field(default_factory=lambda: np.ones(6))
    noise: float = 2.0  # sensor noise sigma, in 8-bit levels
    texture_flip: int = 0  # which of 4 flips of the shared noise tiles this frame uses


@dataclass
class World:
    roads: list[Road] = field(default_factory=list)
    crosswalks: list[Crosswalk] = field(default_factory=list)
    objects: list[Thing] = field(default_factory=list)  # vehicles and pedestrians: the GT objects
    statics: list[Thing] = field(default_factory=list)  # buildings, poles, trees: occluders, no GT
    look: Look = field(default_factory=Look)


def rot2(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s], [s, c]])


def box_corners_2d(box: np.ndarray, grow: float = 0.0) -> np.ndarray:
    """Footprint corners (4, 2) of a (x, y, z, l, w, h, yaw) box, counter-clockwise."""
    x, y, _, length, width, _, yaw = box
    hl, hw = length / 2 + grow, width / 2 + grow
    local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
    return local @ rot2(yaw).T + np.array([x, y])


def box_corners_3d(box: np.ndarray) -> np.ndarray:
    """The 8 corners (8, 3) of a box: bottom four, then top four."""
    c2 = box_corners_2d(box)
    z0, h = box[2], box[5]
    return np.concatenate([np.c_[c2, np.full(4, z0)], np.c_[c2, np.full(4, z0 + h)]])


def _part(base: np.ndarray, yaw: float, local_center, size, material, color) -> Part:
    """A part placed in the local frame of its thing (x along its heading, z up from the ground)."""
    xy = rot2(yaw) @ np.asarray(local_center[:2]) + base[:2]
    return Part(np.array([xy[0], xy[1], base[2] + local_center[2]]), np.asarray(size, float), yaw, material,
                np.asarray(color, float))


def make_vehicle(kind: str, x: float, y: float, yaw: float, size, color) -> Thing:
    length, width, height = size
    base = np.array([x, y, 0.0])
    color = np.asarray(color, float)
    if kind == "car":
        body_h = 0.55 * height
        parts = [_part(base, yaw, (0, 0, body_h / 2), (length, width, body_h), BODY, color),
                 _part(base, yaw, (-0.06 * length, 0, body_h + (height - body_h) / 2),
                       (0.55 * length, 0.92 * width, height - body_h), CABIN, color)]
    elif kind == "van":
        parts = [_part(base, yaw, (0, 0, height / 2), (length, width, height), VAN, color)]
    elif kind == "truck":
        cab = min(2.3, 0.3 * length)
        cargo = np.array([0.92, 0.92, 0.92]) if color.mean() < 0.3 else color[::-1] * 0.5 + 0.45
        parts = [_part(base, yaw, (length / 2 - cab / 2, 0, 0.4 * height), (cab, width, 0.8 * height), VAN, color),
                 _part(base, yaw, (-cab / 2 - 0.1, 0, height / 2), (length - cab - 0.2, width, height), CARGO, cargo)]
    elif kind == "bus":
        parts = [_part(base, yaw, (0, 0, height / 2), (length, width, height), BUS, color)]
    else:
        raise ValueError(f"unknown vehicle kind {kind!r}")
    return Thing("vehicle", parts, np.array([x, y, 0.0, length, width, height, yaw]), kind)


def make_pedestrian(x: float, y: float, yaw: float, height: float, upper, lower, skin) -> Thing:
    base = np.array([x, y, 0.0])
    legs = 0.47 * height
    head = 0.13 * height
    torso = height - legs - head
    parts = [_part(base, yaw, (0, 0, legs / 2), (0.28, 0.36, legs), PED, lower),
             _part(base, yaw, (0, 0, legs + torso / 2), (0.3, 0.5, torso), PED, upper),
             _part(base, yaw, (0, 0, height - head / 2), (0.2, 0.18, head), HEAD, skin)]
    return Thing("pedestrian", parts, np.array([x, y, 0.0, 0.6, 0.6, height, yaw]), "adult")


def make_building(x, y, yaw, length, depth, height, color) -> Thing:
    base = np.array([x, y, 0.0])
    return Thing("static", [_part(base, yaw, (0, 0, height / 2), (length, depth, height), BUILDING, color)],
                 np.array([x, y, 0.0, length, depth, height, yaw]), "building")


def make_pole(x, y, height) -> Thing:
    base = np.array([x, y, 0.0])
    return Thing("static", [_part(base, 0.0, (0, 0, height / 2), (0.22, 0.22, height), POLE, (0.45, 0.45, 0.45))],
                 np.array([x, y, 0.0, 0.22, 0.22, height, 0.0]), "pole")


def make_tree(x, y, yaw, trunk_h, crown, green) -> Thing:
    base = np.array([x, y, 0.0])
    parts = [_part(base, yaw, (0, 0, trunk_h / 2), (0.35, 0.35, trunk_h), TRUNK, (0.15, 0.25, 0.35)),
             _part(base, yaw, (0, 0, trunk_h + crown / 2 - 0.3), (crown, crown, crown), CROWN, green)]
    return Thing("static", parts, np.array([x, y, 0.0, crown, crown, trunk_h + crown - 0.3, yaw]), "tree")


class Occupancy:
    """A metric raster of what the layout has already used, to keep things from overlapping.

    Footprints (convex) cover cells by the NumPy cell rule of roads.py (`convex_window`), as do the
    drivable, sidewalk and crossing layers here, so the layout, and with it every object of the
    ground truth, does not depend on the OpenCV version.
    """

    def __init__(self, grid: BevGrid):
        self.grid = grid
        self.used = np.zeros(grid.shape, bool)

    def _window(self, poly: np.ndarray):
        win = convex_window(self.grid, poly)
        return (None, None) if win is None else (win[:2], win[2])

    def overlaps(self, poly: np.ndarray, layer: np.ndarray | None = None) -> bool:
        win, m = self._window(poly)
        if win is None:
            return True
        src = self.used if layer is None else layer
        return bool(np.any(src[win][m]))

    def inside(self, poly: np.ndarray, layer: np.ndarray) -> bool:
        win, m = self._window(poly)
        return win is not None and bool(np.all(layer[win][m]))

    def mark(self, poly: np.ndarray) -> None:
        win, m = self._window(poly)
        if win is not None:
            self.used[win] |= m


# ----------------------------------------------------------------------------------------------
# Random layout


def _random_road_params(rng: np.random.Generator, main: bool) -> dict:
    one_way = rng.random() < (0.12 if main else 0.15)
    fwd = int(rng.choice([1, 1, 2, 2, 3] if main else [1, 1, 1, 2]))
    back = 0 if one_way else (fwd if rng.random() < 0.8 else int(rng.integers(1, 3)))
    return dict(
        lanes_fwd=fwd,
        lanes_back=back,
        lane_width=float(rng.uniform(3.0, 3.7)),
        sidewalk=float(rng.uniform(1.5, 4.0)) if rng.random() < 0.85 else 0.0,
        center_line=str(rng.choice(["dashed", "solid", "double", "none"], p=[0.45, 0.25, 0.25, 0.05])),
        yellow_center=bool(rng.random() < 0.35),
        edge_lines=bool(rng.random() < 0.6),
    )


def random_roads(rng: np.random.Generator) -> tuple[list[Road], list[Crosswalk]]:
    """The ego's road (straight or curved) plus 0-2 junctions and maybe a parallel street."""
    p = _random_road_params(rng, main=True)
    ego_lane = int(rng.integers(p["lanes_fwd"]))
    curvature = 0.0 if rng.random() < 0.5 else float(rng.choice([-1, 1]) / rng.uniform(60.0, 400.0))
    s_max = 200.0 if curvature == 0 else min(200.0, 2.0 / abs(curvature))
    path, heading = arc_points(curvature, -s_max, s_max)
    left = np.stack([-np.sin(heading), np.cos(heading)], axis=1)
    main = Road(path + (ego_lane + 0.5) * p["lane_width"] * left, **p)
    roads, crosswalks = [main], []

    n_junctions = int(rng.choice([0, 1, 1, 2], p=[0.25, 0.35, 0.2, 0.2]))
    taken: list[float] = []
    for _ in range(n_junctions):
        s_j = float(rng.uniform(-45.0, 70.0))
        if any(abs(s_j - s) < 40 for s in taken):
            continue
        taken.append(s_j)
        i = int(np.clip(round(s_j + s_max), 0, len(path) - 1))  # path points are 1 m apart from -s_max
        at, t = main.points[i], main.tangents[i]
        alpha = np.radians(rng.uniform(65.0, 115.0))
        d = rot2(alpha) @ t
        q = _random_road_params(rng, main=False)
        tee = rng.random() < 0.4
        if tee and rng.random() < 0.5:
            d = -d
        cross = Road(straight_points(at, d, 0.0 if tee else -200.0, 200.0), **q)
        roads.append(cross)
        if rng.random() < 0.6:  # zebra crossings on the arms next to the junction
            sin_a = abs(np.sin(alpha))
            gap_main = (max(cross.half_left, cross.half_right) + cross.sidewalk) / sin_a + 2.0
            for sign in (-1, 1):
                crosswalks.append(Crosswalk(at + sign * gap_main * t, t, -main.half_right, main.half_left))
            gap_cross = (max(main.half_left, main.half_right) + main.sidewalk) / sin_a + 2.0
            for sign in ((1,) if tee else (-1, 1)):
                crosswalks.append(Crosswalk(at + sign * gap_cross * d, d, -cross.half_right, cross.half_left))
    if curvature == 0 and rng.random() < 0.35:  # a parallel street to one side
        y = float(rng.choice([-1, 1]) * rng.uniform(30.0, 55.0))
        roads.append(Road(straight_points(np.array([0.0, y]), np.array([1.0, 0.0]), -200.0, 200.0),
                          **_random_road_params(rng, main=False)))
    return roads, crosswalks


def random_look(rng: np.random.Generator, n_cameras: int) -> Look:
    overcast = rng.random() < 0.3
    az, el = rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(12.0, 70.0))
    sun = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    grey = rng.uniform(0.55, 0.8)
    zenith = np.array([grey, grey, grey]) * rng.uniform(0.95, 1.05, 3) if overcast else \
        np.array([rng.uniform(0.6, 0.85), rng.uniform(0.4, 0.6), rng.uniform(0.2, 0.4)])
    horizon = np.clip(zenith * 0.4 + rng.uniform(0.55, 0.65), 0, 1)
    grass = [np.array([0.2, 0.42, 0.3]), np.array([0.22, 0.38, 0.42]), np.array([0.3, 0.42, 0.48]),
             np.array([0.35, 0.36, 0.37])][int(rng.integers(4))] * rng.uniform(0.8, 1.2)
    a = rng.uniform(0.22, 0.45)
    return Look(
        sun=sun,
        sun_strength=float(rng.uniform(0.15, 0.3) if overcast else rng.uniform(0.5, 0.8)),
        ambient=float(rng.uniform(0.5, 0.7) if overcast else rng.uniform(0.32, 0.5)),
        shadow=float(rng.uniform(0.1, 0.2) if overcast else rng.uniform(0.35, 0.55)),
        sky_zenith=zenith,
        sky_horizon=horizon,
        fog_distance=float(rng.uniform(150.0, 800.0)),
        grass=np.clip(grass, 0, 1),
        asphalt=np.clip(np.array([a, a, a]) * rng.uniform(0.95, 1.05, 3), 0, 1),
        sidewalk=np.clip(np.array([0.6, 0.62, 0.64]) * rng.uniform(0.8, 1.15) * rng.uniform(0.95, 1.05, 3), 0, 1),
        paint=np.clip(np.array([0.88, 0.9, 0.9]) * rng.uniform(0.85, 1.05), 0, 1),
        exposure=float(rng.uniform(1.0, 1.45)),
        camera_gain=rng.uniform(0.94, 1.06, n_cameras),
        noise=float(rng.uniform(1.0, 5.0)),
        texture_flip=int(rng.integers(4)),
    )


LAYOUT_GRID = BevGrid(-128.0, 128.0, -128.0, 128.0, 0.25)


def _place_statics(rng, roads, occ: Occupancy, reserved: np.ndarray, drivable: np.ndarray,
                   statics: list[Thing]) -> None:
    """Buildings behind the sidewalks, poles and trees along their outer edge."""
    facade = [(0.55, 0.62, 0.7), (0.5, 0.5, 0.52), (0.3, 0.35, 0.55), (0.7, 0.72, 0.75), (0.35, 0.42, 0.45),
              (0.45, 0.55, 0.65), (0.25, 0.25, 0.3)]
    for road in roads:
        t, n = road.tangents, road.normals
        for side in (-1, 1):
            if rng.random() < 0.2:
                continue  # an open side: fields, parking lots
            edge = road.half_left if side > 0 else road.half_right
            density = rng.uniform(0.4, 1.0)
            s = float(rng.uniform(-10, 5))
            n_pts = len(road.points)
            while s < n_pts - 1:
                length = float(rng.uniform(8, 30))
                i = int(np.clip(s + length / 2, 0, n_pts - 1))
                s += length + rng.uniform(0.5, 12)
                if rng.random() > density or abs(road.points[i]).max() > 118:
                    continue
                depth, height = float(rng.uniform(7, 22)), float(rng.choice([rng.uniform(3.5, 9), rng.uniform(9, 30)]))
                setback = edge + road.sidewalk + rng.uniform(0.5, 8.0) + depth / 2
                c = road.points[i] + side * setback * n[i]
                yaw = float(np.arctan2(t[i, 1], t[i, 0]))
                b = make_building(c[0], c[1], yaw, length, depth, height,
                                  np.array(facade[int(rng.integers(len(facade)))]) * rng.uniform(0.85, 1.15))
                fp = b.footprint(0.3)
                if not occ.overlaps(fp, reserved) and not occ.overlaps(fp):
                    occ.mark(fp)
                    statics.append(b)
            # poles and trees along the outer edge of the sidewalk (or the verge)
            s = float(rng.uniform(0, 20))
            spacing = rng.uniform(12, 35)
            tree_p = rng.uniform(0.0, 0.7)
            while s < n_pts - 1:
                i = int(s)
                s += spacing * rng.uniform(0.7, 1.3)
                if abs(road.points[i]).max() > 90:
                    continue
                off = edge + max(road.sidewalk - 0.5, 0.8)
                c = road.points[i] + side * off * n[i]
                if rng.random() < tree_p:
                    thing = make_tree(c[0], c[1], float(rng.uniform(0, np.pi)), float(rng.uniform(1.8, 3.0)),
                                      float(rng.uniform(2.0, 4.5)),
                                      np.array([0.15, 0.4, 0.2]) * rng.uniform(0.6, 1.3, 3))
                    fp = box_corners_2d(np.r_[c, 0, 0.5, 0.5, 1, 0])
                else:
                    thing = make_pole(c[0], c[1], float(rng.uniform(4.5, 9.0)))
                    fp = thing.footprint(0.1)
                if not occ.overlaps(fp) and not occ.overlaps(fp, drivable):
                    occ.mark(fp)
                    statics.append(thing)


def random_world(rng: np.random.Generator, n_cameras: int = 6) -> World:
    roads, crosswalks = random_roads(rng)
    g = LAYOUT_GRID
    drivable = drivable_mask(roads, g)
    sidewalk = sidewalk_mask(roads, g, drivable)
    occ = Occupancy(g)
    occ.mark(EGO_FOOTPRINT)
    statics: list[Thing] = []
    reserved = drivable | sidewalk
    _place_statics(rng, roads, occ, reserved, drivable, statics)

    objects: list[Thing] = []
    # Vehicles on lanes, heading along them; the outermost lanes sometimes hold parked cars.
    n_vehicles = int(rng.integers(0, 41))
    lanes = [(p, d, outer) for r in roads for p, d, outer in r.lanes()]
    names = list(VEHICLE_TYPES)
    probs = np.array([VEHICLE_TYPES[k][1] for k in names])
    tries = 0
    while sum(o.kind == "vehicle" for o in objects) < n_vehicles and tries < 8 * n_vehicles + 20:
        tries += 1
        p, d, outer = lanes[int(rng.integers(len(lanes)))]
        i = int(rng.integers(len(p)))
        if np.hypot(*p[i]) > OBJECT_RANGE:
            continue
        kind = names[int(rng.choice(len(names), p=probs))]
        (lr, wr, hr), _ = VEHICLE_TYPES[kind]
        size = (rng.uniform(*lr), rng.uniform(*wr), rng.uniform(*hr))
        yaw = float(np.arctan2(d[i, 1], d[i, 0]) + rng.normal(0, 0.03))
        c = p[i].copy()
        if outer and kind in ("car", "van") and rng.random() < 0.3:  # parked at the kerb
            right = np.array([d[i, 1], -d[i, 0]])
            c += right * rng.uniform(0.4, 0.9)
        c += np.array([-d[i, 1], d[i, 0]]) * rng.normal(0, 0.15)
        v = make_vehicle(kind, c[0], c[1], yaw, size,
                         CAR_COLORS[int(rng.integers(len(CAR_COLORS)))] * rng.uniform(0.85, 1.1))
        fp = v.footprint(0.4)
        if occ.overlaps(fp) or not occ.inside(v.footprint(-0.3), drivable):
            continue
        occ.mark(fp)
        objects.append(v)

    # Pedestrians on sidewalks and zebra crossings, alone or in small groups walking together
    # (synth version 3; version 2 placed 0-25 independent people, 1.6 of them inside +-25 m).
    walk = sidewalk | polygon_cells(g, [c.band() for c in crosswalks])
    xs, ys = g.cell_centers()
    rr, cc = np.nonzero(walk)
    near = np.hypot(xs[rr], ys[cc]) < OBJECT_RANGE - 10
    rr, cc = rr[near], cc[near]
    n_groups = int(rng.choice([0, rng.integers(1, 10), rng.integers(6, 21)], p=PED_GROUPS_P))

    def place(x: float, y: float, heading: float) -> bool:
        i, j = int((g.x_max - x) // g.resolution), int((g.y_max - y) // g.resolution)
        if not (0 <= i < g.height and 0 <= j < g.width and walk[i, j]):
            return False
        ped = make_pedestrian(x, y, heading, float(rng.uniform(1.5, 1.9)),
                              CLOTHES[int(rng.integers(len(CLOTHES)))] * rng.uniform(0.8, 1.2),
                              CLOTHES[int(rng.integers(len(CLOTHES)))] * rng.uniform(0.8, 1.2),
                              SKIN[int(rng.integers(len(SKIN)))])
        fp = ped.footprint(0.15)
        if occ.overlaps(fp):
            return False
        occ.mark(fp)
        objects.append(ped)
        return True

    for _ in range(n_groups):
        size = 1 + int(rng.choice(len(PED_GROUP_SIZE_P), p=PED_GROUP_SIZE_P))
        heading = float(rng.uniform(-np.pi, np.pi))
        last = None
        for _ in range(4 if len(rr) else 0):  # a free spot for the group's first member
            k = int(rng.integers(len(rr)))
            anchor = np.array([xs[rr[k]], ys[cc[k]]]) + rng.uniform(-0.1, 0.1, 2)
            if place(anchor[0], anchor[1], heading + float(rng.normal(0, 0.3))):
                last = anchor
                break
        if last is None:
            continue
        for _ in range(size - 1):
            # the next member beside or behind one already placed, 0.7-1.3 m away, same way roughly
            for _ in range(4):
                ang = heading + float(rng.choice([np.pi / 2, -np.pi / 2, np.pi])) + float(rng.normal(0, 0.2))
                r = float(rng.uniform(0.7, 1.3))
                xy = last + r * np.array([np.cos(ang), np.sin(ang)])
                if place(xy[0], xy[1], heading + float(rng.normal(0, 0.3))):
                    last = xy
                    break
    return World(roads, crosswalks, objects, statics, random_look(rng, n_cameras))


def empty_world(roads: list[Road] | None = None) -> World:
    """A hand-built world starts here: a straight two-lane road along x, nothing on it."""
    if roads is None:
        roads = [Road(straight_points(np.array([0.0, 1.75]), np.array([1.0, 0.0]), -200.0, 200.0), 1, 1, 3.5, 2.5)]
    return World(roads=roads)


__all__ = [
    "Look",
    "Part",
    "Thing",
    "World",
    "box_corners_2d",
    "box_corners_3d",
    "empty_world",
    "make_building",
    "make_pedestrian",
    "make_pole",
    "make_tree",
    "make_vehicle",
    "random_world",
]
