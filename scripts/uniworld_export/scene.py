"""One NAVSIM scene -> a uniworld scene folder (README "Scene format", version 2)."""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass

import numpy as np

from . import EXPORTER_VERSION, agents, camera, gpkg, openscene
from .errors import ExportError, SkipScene
from .nuplan_db import LogDb
from .se2 import SceneFrame, interpolate, nearest

HISTORY_FRAMES, FUTURE_FRAMES, CURRENT = 20, 40, 19
FRAME_COUNT = HISTORY_FRAMES + FUTURE_FRAMES
STATE_COUNT = 70  # t-1.9 … t+5.0
STEP_US = 100_000
# Ego poses further apart than this around a wanted time are a gap, not something to bridge.
MAX_EGO_GAP_US = 250_000


@dataclass
class Options:
    nuplan_sensor_blobs: str | None
    navsim_sensor_blobs: str | None
    allow_2hz: bool
    max_frame_offset_ms: float = 50.0


def frame_times_us(t_us: int, first: int, count: int) -> list[int]:
    return [t_us + (k + first) * STEP_US for k in range(count)]


def ego_states(db: LogDb, log_token: bytes, t_us: int, frame: SceneFrame, where: str):
    """70 rear-axle states from the DB's ego_pose rows, interpolated to t-1.9 … t+5.0."""
    want = np.array(frame_times_us(t_us, -CURRENT, STATE_COUNT), dtype=np.float64)
    rows = db.ego_poses(log_token, int(want[0]) - MAX_EGO_GAP_US, int(want[-1]) + MAX_EGO_GAP_US)
    if len(rows) < 2:
        raise SkipScene("no ego poses", f"{where}: table `ego_pose` has {len(rows)} rows around t")
    ts = rows[:, 0]
    for w in want:
        i = nearest(ts, w)
        if abs(ts[i] - w) > MAX_EGO_GAP_US or w < ts[0] or w > ts[-1]:
            raise SkipScene("ego pose gap", f"{where}: no ego_pose within {MAX_EGO_GAP_US / 1000:.0f} ms of t{(w - t_us) / 1e6:+.1f} s")
    s = interpolate(want, ts, rows[:, 1:], heading_column=2)
    out = []
    for x, y, h, vx, vy, ax, ay in s.tolist():
        px, py, ph = frame.pose(x, y, h)
        out.append({"x": px, "y": py, "heading": ph, "vx": vx, "vy": vy, "ax": ax, "ay": ay})
    return out


def _pick_frames(db: LogDb, cam: dict, t_us: int, keyframes: list[dict], opts: Options, where: str):
    """(path, provenance entry) for each of the 60 frames."""
    want = frame_times_us(t_us, -CURRENT, FRAME_COUNT)
    picks = []
    if not opts.allow_2hz or opts.nuplan_sensor_blobs:
        if not opts.nuplan_sensor_blobs:
            raise ExportError("--nuplan-sensor-blobs is needed (or --navsim-sensor-blobs with --allow-2hz)")
        images = db.images(cam["token"], want[0] - 200_000, want[-1] + 200_000)
        stamps = [ts for _, _, ts in images]
        for i, w in enumerate(want):
            if not images:
                raise SkipScene("no CAM_F0 images", f"{where}: table `image` has no CAM_F0 images around t")
            k = nearest(stamps, w)
            tok, fname, ts = images[k]
            off_ms = (ts - w) / 1000.0
            if abs(off_ms) > opts.max_frame_offset_ms:
                raise SkipScene(
                    "camera frame too far",
                    f"{where}: frame {i} (t{(w - t_us) / 1e6:+.1f} s): nearest CAM_F0 image is {off_ms:+.1f} ms away "
                    f"(more than --max-frame-offset-ms {opts.max_frame_offset_ms:g})",
                )
            picks.append((os.path.join(opts.nuplan_sensor_blobs, fname),
                          {"index": i, "wanted_us": w, "actual_us": ts, "offset_ms": off_ms, "image_token": tok, "source": "nuplan_10hz"}))
        return picks, []
    if not opts.navsim_sensor_blobs:
        raise ExportError("--allow-2hz needs --navsim-sensor-blobs")
    stamps = [int(f["timestamp"]) for f in keyframes]
    for i, w in enumerate(want):
        # The latest keyframe at or before w (the earliest for the first frames), held.
        k = max(0, int(np.searchsorted(stamps, w, side="right")) - 1)
        f = keyframes[k]
        try:
            rel = f["cams"]["CAM_F0"]["data_path"]
        except Exception as e:
            raise ExportError(f"{where}: keyframe {f['token']}: field `cams.CAM_F0.data_path` missing") from e
        off_ms = (stamps[k] - w) / 1000.0
        picks.append((os.path.join(opts.navsim_sensor_blobs, rel),
                      {"index": i, "wanted_us": w, "actual_us": stamps[k], "offset_ms": off_ms,
                       "image_token": os.path.splitext(os.path.basename(rel))[0], "source": "navsim_2hz_held"}))
    return picks, ["camera_2hz_held"]


def build(log_name: str, frames: list[dict], index: int, db: LogDb, nmap: gpkg.NuplanMap, opts: Options):
    """(scene.json dict, 60 (context, dynamic) images, provenance dict) for `frames[index]`."""
    cur = frames[index]
    token = str(cur["token"])
    where = f"{log_name}: token {token}"
    keyframes = openscene.window(frames, index, log_name)
    if not cur["roadblock_ids"]:
        raise SkipScene("no route", f"{where}: field `roadblock_ids` is empty")
    t_us = int(cur["timestamp"])
    origin = openscene.ego_pose(cur)
    frame = SceneFrame(origin)
    log = db.log()
    cam = db.camera(log["token"])

    states = ego_states(db, log["token"], t_us, frame, where)
    # Waypoints: navsim's targets, the future keyframes' poses relative to the current one.
    waypoints = []
    for f in keyframes[openscene.HISTORY_KEYFRAMES + 1:openscene.HISTORY_KEYFRAMES + 9]:
        p = openscene.ego_pose(f)
        x, y, h = frame.pose(p.x, p.y, p.heading)
        waypoints.append({"x": x, "y": y, "heading": h})
    future = [{k: s[k] for k in ("x", "y", "heading")} for s in states[CURRENT + 1:CURRENT + 1 + FUTURE_FRAMES]]

    dyn = np.asarray(cur["ego_dynamic_state"], dtype=np.float64).reshape(-1)
    cmd = openscene.command(cur, where)
    k_scaled = camera.scale_intrinsics(cam["intrinsic"], cam["width"], cam["height"])

    kf_times = [(int(f["timestamp"]) - t_us) / 1e6 for f in keyframes]
    state_times = [(k - CURRENT) / 10.0 for k in range(STATE_COUNT)]
    tracks = agents.tracks(keyframes, kf_times, state_times, frame, where)
    for a in tracks:
        if not (a["length"] > 0 and a["width"] > 0 and a["height"] > 0):
            raise ExportError(f"{where}: track {a['id']}: box size {a['length']} x {a['width']} x {a['height']}, expected positive")

    m = gpkg.extract(nmap, frame, (origin.x, origin.y), origin.heading, [str(r) for r in cur["roadblock_ids"]])

    picks, degraded = _pick_frames(db, cam, t_us, keyframes, opts, where)
    images = []
    expect = None if degraded else (cam["width"], cam["height"])
    cache = {}
    for path, _ in picks:
        if path not in cache:
            cache[path] = camera.resize_both(camera.load_jpeg(path, expect))
        images.append(cache[path])

    scene = {
        "format_version": 2,
        "name": token,
        "seed": None,
        "frame_rate_hz": 10.0,
        "frame_times": [round((k - CURRENT) / 10.0, 1) for k in range(FRAME_COUNT)],
        "current_frame": CURRENT,
        "camera": {"width": 448, "height": 256, **k_scaled, "position": [float(v) for v in cam["translation"]]},
        "ego_states": states,
        "ego_status": {"velocity": [float(dyn[0]), float(dyn[1])], "acceleration": [float(dyn[2]), float(dyn[3])], "driving_command": cmd},
        "future_trajectory": future,
        "waypoints": waypoints,
        "maneuver": cmd if cmd in ("left", "right") else "straight",
        "agents": tracks,
        "map": m,
    }
    provenance = {
        "exporter": EXPORTER_VERSION,
        "token": token,
        "log_name": log_name,
        "map_location": str(cur["map_location"]),
        "scene_token": str(cur.get("scene_token", "")),
        "timestamp_us": t_us,
        "map_file": os.path.relpath(nmap.path, os.path.dirname(os.path.dirname(os.path.dirname(nmap.path)))),
        "degraded": degraded,
        "interpolated": [
            "ego_states: nuPlan ego_pose rows, linear in time (heading unwrapped) at t-1.9 … t+5.0",
            "agents: the 2 Hz keyframe boxes, linear between the keyframes each track is seen in; absent (valid false) outside; seen once: held",
            "waypoints: the future keyframes' poses (navsim's targets), not interpolated",
        ] + (["frames: each 10 Hz slot holds the latest 2 Hz keyframe image"] if degraded else []),
        "frames": [p for _, p in picks],
        "not_represented": ["camera rotation and distortion (uniworld's pinhole looks along the heading)", "traffic lights"],
    }
    return scene, images, provenance


def write(out_dir: str, token: str, scene: dict, images, provenance: dict, force: bool) -> str:
    """Writes DIR/<token>/ through a temporary folder renamed when whole."""
    final = os.path.join(out_dir, token)
    if os.path.exists(final) and not force:
        raise SkipScene("exists", f"{final} exists (pass --force to replace it)")
    tmp = os.path.join(out_dir, f".{token}.partial-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        os.makedirs(os.path.join(tmp, "frames"))
        for i, (ctx, dyn) in enumerate(images):
            ctx.save(os.path.join(tmp, "frames", f"rgb_{i:02d}.png"))
            dyn.save(os.path.join(tmp, "frames", f"dyn_{i:02d}.png"))
        with open(os.path.join(tmp, "scene.json"), "w") as f:
            json.dump(scene, f, indent=1)
        with open(os.path.join(tmp, "provenance.json"), "w") as f:
            json.dump(provenance, f, indent=1)
        if os.path.exists(final):
            shutil.rmtree(final)
        os.rename(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final
