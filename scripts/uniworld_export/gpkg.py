"""nuPlan map GeoPackages (reference navsim-data.md §4): layers read with their feature ids,
reprojected to the map's `projectedCoordSystem` as the devkit does, and the parts NAVSIM v1.1
uses — drivable objects within 100 m, route lanes, the route centreline, the speed limit."""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pyogrio
import shapely
from pyogrio.raw import read as ogr_read

from .errors import ExportError

MAP_RADIUS_M = 100.0
DEFAULT_SPEED_LIMIT = 15.0
CENTERLINE_SEARCH_DEPTH = 30
REAR_AXLE_TO_CENTER = 1.461
LAYERS = {
    "roadblock": "lane_groups_polygons",
    "roadblock_connector": "lane_group_connectors",
    "lane": "lanes_polygons",
    "lane_connector": "lane_connectors",
    "lane_connector_polygon": "gen_lane_connectors_scaled_width_polygons",
    "baseline_path": "baseline_paths",
    "boundary": "boundaries",
    "intersection": "intersections",
    "carpark_area": "carpark_areas",
}


def map_path(maps_dir: str, location: str) -> str:
    """maps/<location>/<version>/map.gpkg, the version from nuplan-maps-v1.0.json when present."""
    location = "us-nv-las-vegas-strip" if location == "las_vegas" else location
    index = os.path.join(maps_dir, "nuplan-maps-v1.0.json")
    if os.path.isfile(index):
        try:
            with open(index) as f:
                version = json.load(f)[location]["version"]
        except Exception as e:
            raise ExportError(f"{index}: no version for map {location!r}: {e}") from e
    else:
        loc_dir = os.path.join(maps_dir, location)
        versions = sorted(os.listdir(loc_dir)) if os.path.isdir(loc_dir) else []
        if len(versions) != 1:
            raise ExportError(f"{loc_dir}: expected one map version folder (or {index}), found {versions}")
        version = versions[0]
    path = os.path.join(maps_dir, location, version, "map.gpkg")
    if not os.path.isfile(path):
        raise ExportError(f"{path}: map GeoPackage not found for location {location!r}")
    return path


class Layer:
    """One layer: fids, shapely geometries (projected CRS) and columns by name."""

    def __init__(self, fids, geoms, columns: dict):
        self.fids = [int(f) for f in fids]
        self.geoms = geoms
        self.columns = columns
        self.index = {f: i for i, f in enumerate(self.fids)}
        self.tree = shapely.STRtree(geoms) if len(geoms) else None

    def column(self, name: str, i: int):
        return self.columns[name][i]

    def near(self, box) -> list[int]:
        if self.tree is None:
            return []
        return sorted(int(i) for i in self.tree.query(box, predicate="intersects"))


class NuplanMap:
    def __init__(self, path: str):
        self.path = path
        try:
            present = {str(n) for n, _ in pyogrio.list_layers(path)}
        except Exception as e:
            raise ExportError(f"{path}: not a readable GeoPackage: {e}") from e
        if "meta" not in present:
            raise ExportError(f"{path}: no `meta` layer (expected nuPlan's map GeoPackage)")
        self.crs = self._projected_crs()
        self.layers = {}
        for key, name in LAYERS.items():
            if name not in present:
                if key in ("carpark_area", "boundary", "intersection", "roadblock_connector", "lane_connector", "lane_connector_polygon"):
                    self.layers[key] = Layer([], np.array([], dtype=object), {})
                    continue
                raise ExportError(f"{path}: layer `{name}` missing")
            self.layers[key] = self._read(name)

    def _projected_crs(self) -> str:
        _, _, _, fields = ogr_read(self.path, layer="meta", read_geometry=False)
        meta = dict(zip([str(k) for k in fields[0]], [str(v) for v in fields[1]]))
        if "projectedCoordSystem" not in meta:
            raise ExportError(f"{self.path}: layer `meta`: no key `projectedCoordSystem`")
        return meta["projectedCoordSystem"]

    def _read(self, name: str) -> Layer:
        try:
            meta, fids, wkb, fields = ogr_read(self.path, layer=name, return_fids=True)
        except Exception as e:
            raise ExportError(f"{self.path}: layer `{name}`: {e}") from e
        geoms = shapely.from_wkb(wkb)
        stored = meta.get("crs")
        if stored and stored != self.crs:
            # The devkit reprojects every layer to projectedCoordSystem; so do we.
            import pyproj

            try:
                tf = pyproj.Transformer.from_crs(stored, self.crs, always_xy=True)
            except Exception as e:
                raise ExportError(f"{self.path}: layer `{name}`: cannot reproject {stored} -> {self.crs}: {e}") from e
            geoms = shapely.transform(geoms, lambda xy: np.column_stack(tf.transform(xy[:, 0], xy[:, 1])))
        columns = {str(c): v for c, v in zip(meta["fields"], fields)}
        return Layer(fids, geoms, columns)


def _ring(poly) -> list:
    """Exterior ring without the repeated first point (the largest part of a multi-polygon)."""
    if poly.geom_type == "MultiPolygon":
        poly = max(poly.geoms, key=lambda p: p.area)
    coords = np.asarray(poly.exterior.coords)[:-1, :2]
    return coords


def _fid_value(v) -> int | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return int(f) if math.isfinite(f) else None


def extract(m: NuplanMap, frame, rear_axle_global, heading: float, roadblock_ids: list[str]) -> dict:
    """The scene's `map` section (scene frame), the route's lane ids and centreline.

    `frame` is a se2.SceneFrame; `rear_axle_global` (x, y) and `heading` are the ego's at t."""
    cx = rear_axle_global[0] + REAR_AXLE_TO_CENTER * math.cos(heading)
    cy = rear_axle_global[1] + REAR_AXLE_TO_CENTER * math.sin(heading)
    box = shapely.box(cx - MAP_RADIUS_M, cy - MAP_RADIUS_M, cx + MAP_RADIUS_M, cy + MAP_RADIUS_M)
    L = m.layers

    def to_scene(coords):
        return [[float(x), float(y)] for x, y in frame.point(np.asarray(coords)[:, :2])]

    polygons = []
    roadblocks = L["roadblock"].near(box)
    rb_fids = {L["roadblock"].fids[i] for i in roadblocks}
    for i in roadblocks:
        polygons.append({"id": str(L["roadblock"].fids[i]), "kind": "roadblock", "points": to_scene(_ring(L["roadblock"].geoms[i]))})
    lanes = L["lane"]
    for i, f in enumerate(lanes.fids):
        if _fid_value(lanes.column("lane_group_fid", i)) in rb_fids:
            polygons.append({"id": str(f), "kind": "lane", "points": to_scene(_ring(lanes.geoms[i]))})
    rbc_fids = {L["roadblock_connector"].fids[i] for i in L["roadblock_connector"].near(box)}
    lc = L["lane_connector"]
    lc_of_rbc = {f for i, f in enumerate(lc.fids) if _fid_value(lc.column("lane_group_connector_fid", i)) in rbc_fids}
    lcp = L["lane_connector_polygon"]
    for i in range(len(lcp.fids)):
        f = _fid_value(lcp.column("lane_connector_fid", i))
        if f in lc_of_rbc:
            polygons.append({"id": str(f), "kind": "lane_connector", "points": to_scene(_ring(lcp.geoms[i]))})
    for key in ("intersection", "carpark_area"):
        for i in L[key].near(box):
            polygons.append({"id": str(L[key].fids[i]), "kind": key, "points": to_scene(_ring(L[key].geoms[i]))})

    # Route: the roadblock ids in order, once each; route lanes = every lane and lane connector
    # of a route roadblock or roadblock connector (navsim's route_lane_ids).
    route = list(dict.fromkeys(str(r) for r in roadblock_ids))
    route_set = {int(r) for r in route if r.lstrip("-").isdigit()}
    route_lanes = [f for i, f in enumerate(lanes.fids) if _fid_value(lanes.column("lane_group_fid", i)) in route_set]
    route_lanes += [f for i, f in enumerate(lc.fids) if _fid_value(lc.column("lane_group_connector_fid", i)) in route_set]
    if not route_lanes:
        raise ExportError(f"{m.path}: none of the route's roadblock ids {route[:5]}… is a roadblock or roadblock connector with lanes")

    start, centerline = _centerline(m, set(route_lanes), rear_axle_global, heading)
    speed = DEFAULT_SPEED_LIMIT
    if start in lanes.index and "speed_limit_mps" in lanes.columns:
        v = lanes.column("speed_limit_mps", lanes.index[start])
        if v is not None and math.isfinite(float(v)) and 0 < float(v) < 100:
            speed = float(v)

    lane_lines = []
    b = L["boundary"]
    for i in b.near(box):
        kind = "dashed" if _fid_value(b.column("boundary_type_fid", i)) == 0 else "edge"
        part = b.geoms[i].intersection(box)
        for g in getattr(part, "geoms", [part]):
            if g.geom_type == "LineString" and len(g.coords) >= 2:
                lane_lines.append({"kind": kind, "points": to_scene(np.asarray(g.coords))})

    poses = []
    for x, y, h in centerline:
        poses.append(dict(zip(("x", "y", "heading"), frame.pose(x, y, h))))
    return {
        "polygons": polygons,
        "lane_lines": lane_lines,
        "route_centerline": poses,
        "route_lane_ids": [str(f) for f in route_lanes],
        "speed_limit": speed,
    }


def _baselines(m: NuplanMap) -> dict:
    """Baseline path (LineString, driving direction) of each lane and lane connector fid."""
    bp = m.layers["baseline_path"]
    out = {}
    for i in range(len(bp.fids)):
        for col in ("lane_fid", "lane_connector_fid"):
            if col in bp.columns:
                f = _fid_value(bp.column(col, i))
                if f is not None:
                    out[f] = bp.geoms[i]
    return out


def _centerline(m: NuplanMap, route_lanes: set, rear_axle, heading: float):
    """PDM-Closed's centreline: the route lane under the rear axle with the smallest heading
    error (else the nearest), then its successors on the route (lane -> connector leaving it ->
    the lane it enters), up to 30 deep; their baseline paths concatenated as (x, y, heading)."""
    base = _baselines(m)
    L = m.layers
    point = shapely.Point(rear_axle)
    geoms = {}
    for i, f in enumerate(L["lane"].fids):
        geoms[f] = L["lane"].geoms[i]
    lcp = L["lane_connector_polygon"]
    for i in range(len(lcp.fids)):
        f = _fid_value(lcp.column("lane_connector_fid", i))
        if f is not None:
            geoms[f] = lcp.geoms[i]
    candidates = [f for f in sorted(route_lanes) if f in base]
    if not candidates:
        raise ExportError(f"{m.path}: layer `baseline_paths`: no route lane has a baseline path")

    def heading_error(f):
        line = base[f]
        s = line.project(point)
        a, b = line.interpolate(max(s - 0.5, 0.0)), line.interpolate(min(s + 0.5, line.length))
        h = math.atan2(b.y - a.y, b.x - a.x)
        return abs((h - heading + math.pi) % (2 * math.pi) - math.pi)

    under = [f for f in candidates if f in geoms and geoms[f].contains(point)]
    start = min(under, key=heading_error) if under else min(candidates, key=lambda f: base[f].distance(point))

    lc = L["lane_connector"]
    leaving = {}
    for i, f in enumerate(lc.fids):
        leaving.setdefault(_fid_value(lc.column("exit_lane_fid", i)), []).append(f)
    entering = {f: _fid_value(lc.column("entry_lane_fid", i)) for i, f in enumerate(lc.fids)}
    plan, seen = [start], {start}
    for _ in range(CENTERLINE_SEARCH_DEPTH):
        cur = plan[-1]
        nxt = [entering[cur]] if cur in entering else sorted(leaving.get(cur, []))
        nxt = [n for n in nxt if n in route_lanes and n not in seen]
        if not nxt:
            break
        plan.append(nxt[0])
        seen.add(nxt[0])
    pts = []
    for f in plan:
        if f not in base:
            continue
        for p in np.asarray(base[f].coords)[:, :2]:
            if not pts or (p[0], p[1]) != pts[-1]:
                pts.append((float(p[0]), float(p[1])))
    if len(pts) < 2:
        raise ExportError(f"{m.path}: the route centreline from lane {start} has {len(pts)} points, expected at least 2")
    xy = np.asarray(pts)
    d = np.diff(xy, axis=0)
    h = np.arctan2(d[:, 1], d[:, 0])
    h = np.append(h, h[-1])
    return start, [(x, y, hh) for (x, y), hh in zip(pts, h)]
