"""A minimal but real nuScenes map expansion (v1.3 JSON) built from synthetic-world road geometry.

`NuScenesMap` loads every layer it knows (it fails on a missing key), so all of them are written,
most empty. Filled: node / line / polygon (the geometry), drivable_area (one record per frame, a
polygon per road), road_divider (a road's centre line between opposite directions), lane_divider
(lines between lanes of one direction) and ped_crossing (zebra bands). Dividers are cut where
another road's drivable area is, as the synthetic ground truth cuts them at junctions.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from gaussianbev.runtime.errors import UserError, install_hint
from gaussianbev.runtime.fileio import atomic_write_bytes

from .tables import MAP_CANVAS, make_token

MAP_VERSION = "1.3"
_EMPTY_LIST_LAYERS = ("road_segment", "road_block", "lane", "walkway", "stop_line", "carpark_area", "traffic_light",
                      "lane_connector")


class MapExpansionBuilder:
    """Accumulates the records of one location's expansion JSON; coordinates are global metres."""

    def __init__(self, location: str):
        if location not in MAP_CANVAS:
            raise ValueError(f"unknown nuScenes location {location!r}")
        self.location = location
        self.layers: dict[str, list[dict]] = {k: [] for k in ("node", "line", "polygon", "drivable_area",
                                                              "road_divider", "lane_divider", "ped_crossing")}

    def _token(self, kind: str) -> str:
        return make_token(self.location, kind, len(self.layers[kind]))

    def _nodes(self, xy: np.ndarray) -> list[str]:
        tokens = []
        for x, y in np.asarray(xy, np.float64):
            t = self._token("node")
            self.layers["node"].append({"token": t, "x": float(x), "y": float(y)})
            tokens.append(t)
        return tokens

    def add_polygon(self, exterior: np.ndarray, holes: list[np.ndarray] = ()) -> str:
        t = self._token("polygon")
        self.layers["polygon"].append({"token": t, "exterior_node_tokens": self._nodes(exterior),
                                       "holes": [{"node_tokens": self._nodes(h)} for h in holes]})
        return t

    def add_line(self, xy: np.ndarray) -> str:
        t = self._token("line")
        self.layers["line"].append({"token": t, "node_tokens": self._nodes(xy)})
        return t

    def add_drivable_area(self, polygon_tokens: list[str]) -> str:
        t = self._token("drivable_area")
        self.layers["drivable_area"].append({"token": t, "polygon_tokens": list(polygon_tokens)})
        return t

    def add_divider(self, layer: str, xy: np.ndarray) -> str:
        t = self._token(layer)
        rec = {"token": t, "line_token": self.add_line(xy)}
        rec.update({"road_segment_token": None} if layer == "road_divider" else {"lane_divider_segments": []})
        self.layers[layer].append(rec)
        return t

    def add_ped_crossing(self, band: np.ndarray) -> str:
        t = self._token("ped_crossing")
        self.layers["ped_crossing"].append({"token": t, "polygon_token": self.add_polygon(band),
                                            "road_segment_token": None})
        return t

    def to_json(self) -> dict:
        d: dict = {"version": MAP_VERSION, "canvas_edge": list(MAP_CANVAS[self.location])}
        d.update(self.layers)
        d.update({k: [] for k in _EMPTY_LIST_LAYERS})
        d["arcline_path_3"] = {}
        d["connectivity"] = {}
        return d

    def write(self, dataroot: str | os.PathLike) -> Path:
        path = Path(dataroot) / "maps" / "expansion" / f"{self.location}.json"
        atomic_write_bytes(path, json.dumps(self.to_json()).encode())
        return path


def require_shapely() -> None:
    """The one thing the map writer needs beyond the base install (the nuscenes extra brings it)."""
    try:
        import shapely  # noqa: F401
    except ImportError:
        raise UserError("writing a nuScenes map expansion needs shapely; " + install_hint("nuscenes")) from None


def cut_dividers(roads) -> list[tuple[str, np.ndarray]]:
    """(layer, polyline) of every divider of `roads` (ego frame), minus the other roads' drivable area."""
    require_shapely()
    from shapely.geometry import LineString, Polygon
    from shapely.ops import unary_union

    polys = [Polygon(r.polygon()) for r in roads]
    out = []
    for i, road in enumerate(roads):
        others = unary_union([p for j, p in enumerate(polys) if j != i]) if len(roads) > 1 else None
        for points, _style, _yellow in road.dividers():
            layer = "road_divider" if np.array_equal(points, road.points) else "lane_divider"
            line = LineString(points)
            rest = line.difference(others) if others is not None else line
            for part in getattr(rest, "geoms", [rest]):
                if part.geom_type == "LineString" and not part.is_empty and part.length > 0:
                    out.append((layer, np.asarray(part.coords)[:, :2]))
    return out
