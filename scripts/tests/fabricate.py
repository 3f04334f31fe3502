"""A tiny NAVSIM + nuPlan dataset in the real layouts, fabricated from a uniworld synthetic scene
whose truth is known: an OpenScene log pickle (2 Hz keyframes, the real keys), a nuPlan-schema
SQLite log (the tables and columns the exporter reads; tokens as 8-byte blobs, camera columns
pickled), 1920x1080 CAM_F0 JPEGs at 10 Hz with a few ms of timestamp jitter, and a map
GeoPackage with nuPlan's layer names, fids and a `meta` projectedCoordSystem."""

from __future__ import annotations

import hashlib
import json
import math
import os
import pickle
import sqlite3

import numpy as np
import shapely
from PIL import Image
from pyogrio.raw import write as ogr_write

from uniworld_export.se2 import Pose, rotate, yaw_quaternion

LOG = "2021.07.16.20.45.29_veh-35_01095_01486"
LOCATION = "us-nv-las-vegas-strip"
VERSION = "9.15.1915"
UTM = "EPSG:32611"
ORIGIN = Pose(664_200.0, 3_997_300.0, 0.7)  # the scene's t pose in UTM
T_US = 1_626_469_000_000_000
CAM_SIZE = (1920, 1080)
# Camera timestamps are this far off the 10 Hz grid (µs), cycling: the exporter must pick the
# nearest image and record the offset.
JITTER_US = (7_000, -12_000, 3_000, 0, -4_000)


def token(name: str) -> bytes:
    return hashlib.sha256(name.encode()).digest()[:8]


def to_global(x, y, h=0.0):
    g = ORIGIN.compose([x, y])
    return float(g[0]), float(g[1]), h + ORIGIN.heading


def fabricate(scene_dir: str, root: str, *, map_crs: str = UTM, carpark: bool = True) -> dict:
    with open(os.path.join(scene_dir, "scene.json")) as f:
        s = json.load(f)
    states = s["ego_states"]  # 70: t-1.9 … t+5.0
    dirs = {k: os.path.join(root, k) for k in ("navsim_logs", "nuplan_db", "nuplan_blobs", "navsim_blobs", "maps")}
    for d in dirs.values():
        os.makedirs(d, exist_ok=True)
    db_path = os.path.join(dirs["nuplan_db"], f"{LOG}.db")
    db = sqlite3.connect(db_path)
    db.executescript("""
        CREATE TABLE log (token BLOB PRIMARY KEY, vehicle_name VARCHAR(64), date VARCHAR(64), timestamp INTEGER,
                          logfile VARCHAR(64), location VARCHAR(64), map_version VARCHAR(64));
        CREATE TABLE camera (token BLOB PRIMARY KEY, log_token BLOB, channel VARCHAR(64), model VARCHAR(64), translation BLOB,
                             rotation BLOB, intrinsic BLOB, distortion BLOB, width INTEGER, height INTEGER);
        CREATE TABLE image (token BLOB PRIMARY KEY, next_token BLOB, prev_token BLOB, ego_pose_token BLOB, camera_token BLOB,
                            filename_jpg VARCHAR(128), timestamp INTEGER);
        CREATE TABLE ego_pose (token BLOB PRIMARY KEY, timestamp INTEGER, x REAL, y REAL, z REAL, qw REAL, qx REAL, qy REAL, qz REAL,
                               vx REAL, vy REAL, vz REAL, acceleration_x REAL, acceleration_y REAL, acceleration_z REAL,
                               angular_rate_x REAL, angular_rate_y REAL, angular_rate_z REAL, epsg INTEGER, log_token BLOB);
    """)
    log_tok = token("log")
    db.execute("INSERT INTO log VALUES (?,?,?,?,?,?,?)", (log_tok, "veh-35", "2021-07-16", T_US, LOG, LOCATION, "nuplan-maps-v1.0"))
    cam = s["camera"]
    sx, sy = CAM_SIZE[0] / cam["width"], CAM_SIZE[1] / cam["height"]
    k = [[cam["fx"] * sx, 0.0, cam["cx"] * sx], [0.0, cam["fy"] * sy, cam["cy"] * sy], [0.0, 0.0, 1.0]]
    cam_tok = token("cam_f0")
    db.execute("INSERT INTO camera VALUES (?,?,?,?,?,?,?,?,?,?)", (
        cam_tok, log_tok, "CAM_F0", "fabricated", pickle.dumps(list(cam["position"])), pickle.dumps([1.0, 0.0, 0.0, 0.0]),
        pickle.dumps(k), pickle.dumps([0.0] * 5), CAM_SIZE[0], CAM_SIZE[1]))
    # A camera for another channel, which must not be picked.
    db.execute("INSERT INTO camera VALUES (?,?,?,?,?,?,?,?,?,?)", (
        token("cam_b0"), log_tok, "CAM_B0", "fabricated", pickle.dumps([0.0, 0.0, 1.5]), pickle.dumps([0.0, 0.0, 0.0, 1.0]),
        pickle.dumps(k), pickle.dumps([0.0] * 5), CAM_SIZE[0], CAM_SIZE[1]))

    # Ego poses at 20 Hz: the scene's 10 Hz states, and their midpoints.
    def ego_row(i_half):
        a, b = states[i_half // 2], states[min(i_half // 2 + 1, len(states) - 1)]
        w = 0.0 if i_half % 2 == 0 else 0.5
        lerp = {key: a[key] + w * (b[key] - a[key]) for key in ("x", "y", "vx", "vy", "ax", "ay")}
        dh = math.atan2(math.sin(b["heading"] - a["heading"]), math.cos(b["heading"] - a["heading"]))
        x, y, h = to_global(lerp["x"], lerp["y"], a["heading"] + w * dh)
        return x, y, h, lerp
    for i_half in range(2 * len(states) - 1):
        ts = T_US + (i_half - 38) * 50_000
        x, y, h, v = ego_row(i_half)
        q = yaw_quaternion(h)
        db.execute("INSERT INTO ego_pose VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?)", (
            token(f"ego{i_half}"), ts, x, y, 0.6, *q, v["vx"], v["vy"], 0.0, v["ax"], v["ay"], 0.0, 0.0, 0.0, 0.0, 32611, log_tok))

    # CAM_F0 JPEGs at 10 Hz for the 60 frames, upscaled to 1920x1080; CAM_B0 images beside them.
    frame_files = []
    for i in range(60):
        ts = T_US + (i - 19) * 100_000 + JITTER_US[i % len(JITTER_US)]
        stem = token(f"img{i}").hex()
        rel = f"{LOG}/CAM_F0/{stem}.jpg"
        img = Image.open(os.path.join(scene_dir, "frames", f"rgb_{i:02d}.png")).convert("RGB").resize(CAM_SIZE, Image.BICUBIC)
        os.makedirs(os.path.join(dirs["nuplan_blobs"], LOG, "CAM_F0"), exist_ok=True)
        img.save(os.path.join(dirs["nuplan_blobs"], rel), quality=95)
        db.execute("INSERT INTO image VALUES (?,?,?,?,?,?,?)", (bytes.fromhex(stem), None, None, None, cam_tok, rel, ts))
        db.execute("INSERT INTO image VALUES (?,?,?,?,?,?,?)", (token(f"b{i}"), None, None, None, token("cam_b0"), f"{LOG}/CAM_B0/x{i}.jpg", ts))
        frame_files.append(rel)
    db.commit()
    db.close()

    # Map: fids for the scene's polygons; lane groups as nuPlan's (one direction each).
    fid, polys = {}, {}
    for n, p in enumerate(s["map"]["polygons"]):
        fid[p["id"]] = 1000 + n
        polys[p["id"]] = p
    route_ids = s["map"]["route_lane_ids"]

    def gpoly(points):
        return shapely.Polygon([to_global(x, y)[:2] for x, y in points])

    groups = {}  # group fid -> (polygon, [lane fids])
    for pid, p in polys.items():
        if p["kind"] != "lane":
            continue
        _, strip, direction = pid.split("_")[:3]
        groups.setdefault((strip, direction[0]), []).append(pid)
    group_fid, lane_group = {}, {}
    for (strip, d), lanes in sorted(groups.items()):
        # The forward group carries the scene's roadblock polygon (both directions' band); the
        # backward group the union of its lanes, inside it: the drivable area is unchanged.
        g = fid[f"roadblock_{strip}"] if d == "f" else 5000 + int(strip)
        group_fid[(strip, d)] = g
        for lid in lanes:
            lane_group[lid] = g
    rb_geoms, rb_fids = [], []
    for (strip, d), g in sorted(group_fid.items()):
        if d == "f":
            rb_geoms.append(gpoly(polys[f"roadblock_{strip}"]["points"]))
        else:
            u = shapely.union_all([gpoly(polys[lane]["points"]) for lane in groups[(strip, d)]])
            rb_geoms.append(max(u.geoms, key=lambda g: g.area) if u.geom_type == "MultiPolygon" else u)
        rb_fids.append(g)
    for pid, p in polys.items():  # a scene roadblock with no lanes still gets its polygon
        if p["kind"] == "roadblock" and fid[pid] not in rb_fids:
            rb_geoms.append(gpoly(p["points"]))
            rb_fids.append(fid[pid])

    # The route chain: which route lane or connector holds each centreline pose, in order.
    center = s["map"]["route_centerline"]
    route_polys = {r: gpoly(polys[r]["points"]) for r in route_ids}
    chain, segments = [], []
    for q in center:
        pt = shapely.Point(to_global(q["x"], q["y"])[:2])
        holders = [r for r in route_ids if route_polys[r].contains(pt)]
        if not chain:
            first = sorted(holders, key=lambda r: (polys[r]["kind"] != "lane", r))
            chain.append(first[0] if first else route_ids[0])
            segments.append([])
        elif chain[-1] not in holders and holders:
            nxt = sorted(holders, key=lambda r: (r in chain, polys[r]["kind"] == "lane", r))[0]
            if nxt not in chain:
                chain.append(nxt)
                segments.append([])
        segments[-1].append(to_global(q["x"], q["y"])[:2])

    connectors = [r for r in polys if polys[r]["kind"] == "lane_connector"]
    rbc_fid = 7000
    lc_rows = []  # (fid, exit lane fid, entry lane fid, group connector fid)
    for i in range(len(chain) - 1):
        a, b = chain[i], chain[i + 1]
        if polys[b]["kind"] == "lane_connector":
            continue
        if polys[a]["kind"] == "lane_connector":
            lc_rows.append((fid[a], fid[chain[i - 1]], fid[b], rbc_fid))
        else:  # lane -> lane: a connector with no polygon of its own links them
            lc_rows.append((8000 + i, fid[a], fid[b], rbc_fid))
    for c in connectors:
        if not any(r[0] == fid[c] for r in lc_rows):
            lc_rows.append((fid[c], 0, 0, rbc_fid))

    maps_dir = os.path.join(dirs["maps"], LOCATION, VERSION)
    os.makedirs(maps_dir, exist_ok=True)
    gpkg = os.path.join(maps_dir, "map.gpkg")
    to_crs = None
    if map_crs != UTM:
        import pyproj

        tf = pyproj.Transformer.from_crs(UTM, map_crs, always_xy=True)
        to_crs = lambda g: shapely.transform(g, lambda xy: np.column_stack(tf.transform(xy[:, 0], xy[:, 1])))  # noqa: E731

    def layer(name, geoms, columns, gtype, append=True):
        geoms = [to_crs(g) for g in geoms] if to_crs else geoms
        wkb = np.array([shapely.to_wkb(g) for g in geoms], dtype=object)
        names = list(columns)
        ogr_write(gpkg, wkb, [np.asarray(columns[c]) for c in names], names, layer=name, driver="GPKG", geometry_type=gtype,
                  crs=map_crs, append=append)

    lanes = [p for p in polys if polys[p]["kind"] == "lane"]
    layer("lanes_polygons", [gpoly(polys[l]["points"]) for l in lanes], {
        "fid": [fid[l] for l in lanes], "lane_group_fid": [lane_group[l] for l in lanes], "lane_index": list(range(len(lanes))),
        "speed_limit_mps": [s["map"]["speed_limit"]] * len(lanes), "left_boundary_fid": [0] * len(lanes),
        "right_boundary_fid": [0] * len(lanes)}, "Polygon", append=False)
    layer("lane_groups_polygons", rb_geoms, {"fid": rb_fids, "left_boundary_fid": [0] * len(rb_fids)}, "Polygon")
    inter = [p for p in polys if polys[p]["kind"] == "intersection"]
    rbc_geom = gpoly(polys[inter[0]]["points"]) if inter else shapely.box(*to_global(0, 0)[:2], *to_global(1, 1)[:2])
    layer("lane_group_connectors", [rbc_geom], {"fid": [rbc_fid], "from_lane_group_fid": [fid.get("roadblock_0", 0)],
                                                "to_lane_group_fid": [fid.get("roadblock_1", 0)], "intersection_fid": [0]}, "Polygon")
    if inter:
        layer("intersections", [gpoly(polys[i]["points"]) for i in inter], {"fid": [fid[i] for i in inter],
                                                                            "intersection_type_fid": [0] * len(inter)}, "Polygon")
    layer("lane_connectors", [shapely.LineString([to_global(0, 0)[:2], to_global(1, 0)[:2]])] * len(lc_rows), {
        "fid": [r[0] for r in lc_rows], "exit_lane_fid": [r[1] for r in lc_rows], "entry_lane_fid": [r[2] for r in lc_rows],
        "lane_group_connector_fid": [r[3] for r in lc_rows]}, "LineString")
    if connectors:
        layer("gen_lane_connectors_scaled_width_polygons", [gpoly(polys[c]["points"]) for c in connectors],
              {"lane_connector_fid": [fid[c] for c in connectors]}, "Polygon")
    layer("baseline_paths", [shapely.LineString(seg if len(seg) > 1 else seg * 2) for seg in segments], {
        "lane_fid": [float(fid[c]) if polys[c]["kind"] == "lane" else np.nan for c in chain],
        "lane_connector_fid": [float(fid[c]) if polys[c]["kind"] == "lane_connector" else np.nan for c in chain]}, "LineString")
    lines = s["map"]["lane_lines"]
    layer("boundaries", [shapely.LineString([to_global(x, y)[:2] for x, y in l["points"]]) for l in lines],
          {"fid": list(range(1, len(lines) + 1)), "boundary_type_fid": [0 if l["kind"] == "dashed" else 2 for l in lines]}, "LineString")
    carpark_points = [[20.0, -40.0], [40.0, -40.0], [40.0, -25.0], [20.0, -25.0]]
    if carpark:
        layer("carpark_areas", [gpoly(carpark_points)], {"fid": [9001]}, "Polygon")
    ogr_write(gpkg, None, [np.array(["projectedCoordSystem"], dtype=object), np.array([UTM], dtype=object)], ["key", "value"],
              layer="meta", driver="GPKG", append=True)

    # The OpenScene log: keyframes every 0.5 s over t-1.5 … t+5.0, with 2 s of lead-in frames
    # before (too little history for a scene of their own).
    frames = []
    cmd = {"left": 0, "straight": 1, "right": 2, "unknown": 3}[s["ego_status"]["driving_command"]]
    for kf in range(-5, 11):
        si = 19 + 5 * kf
        e = states[max(si, 0)]
        x, y, h = to_global(e["x"], e["y"], e["heading"])
        one_hot = np.zeros(4, dtype=np.int64)
        one_hot[cmd] = 1
        ids, names, boxes, vels = [], [], [], []
        if si >= 0:
            for a in s["agents"]:
                st = a["states"][si]
                if not st.get("valid", True):
                    continue
                rel = rotate(-(h - ORIGIN.heading), np.array([st["x"] - e["x"], st["y"] - e["y"]]))
                v = rotate(-(h - ORIGIN.heading), np.array([st["vx"], st["vy"]]))
                ids.append(a["id"])
                names.append("vehicle")
                boxes.append([rel[0], rel[1], 0.8, a["length"], a["width"], a["height"], st["heading"] - e["heading"]])
                vels.append([v[0], v[1], 0.0])
        tok = token(f"lidar{kf}").hex()
        frames.append({
            "token": tok, "timestamp": T_US + kf * 500_000, "frame_idx": kf + 5, "log_name": LOG, "log_token": log_tok.hex(),
            "vehicle_name": "veh-35", "scene_name": "log-0001-scene", "scene_token": token("scene").hex(), "map_location": LOCATION,
            "roadblock_ids": [str(fid_of_group) for fid_of_group in _route_groups(chain, polys, lane_group, rbc_fid)],
            "ego2global_translation": np.array([x, y, 0.6]), "ego2global_rotation": np.array(yaw_quaternion(h)),
            "ego_dynamic_state": [e["vx"], e["vy"], e["ax"], e["ay"]], "driving_command": one_hot,
            "cams": {"CAM_F0": {"data_path": frame_files[max(si, 0)] if si < 60 else frame_files[59],
                                "cam_intrinsic": np.array(k), "sensor2lidar_translation": np.array(cam["position"])}},
            "anns": {"gt_boxes": np.array(boxes).reshape(-1, 7), "gt_names": np.array(names), "gt_velocity_3d": np.array(vels).reshape(-1, 3),
                     "track_tokens": ids, "instance_tokens": ids},
        })
    with open(os.path.join(dirs["navsim_logs"], f"{LOG}.pkl"), "wb") as f:
        pickle.dump(frames, f)
    # NAVSIM's own 2 Hz blobs (same relative paths) for --allow-2hz.
    for f in frames:
        rel = f["cams"]["CAM_F0"]["data_path"]
        os.makedirs(os.path.dirname(os.path.join(dirs["navsim_blobs"], rel)), exist_ok=True)
        Image.open(os.path.join(dirs["nuplan_blobs"], rel)).save(os.path.join(dirs["navsim_blobs"], rel), quality=95)
    return {"dirs": dirs, "token": frames[5]["token"], "fid": fid, "scene": s, "chain": chain, "carpark": carpark_points,
            "lane_group": lane_group, "route_groups": frames[5]["roadblock_ids"]}


def _route_groups(chain, polys, lane_group, rbc_fid):
    out = []
    for c in chain:
        g = lane_group.get(c, rbc_fid) if polys[c]["kind"] == "lane" else rbc_fid
        if g not in out:
            out.append(g)
    return out
