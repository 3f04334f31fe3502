"""NAVSIM / OpenScene log pickles: a list of 2 Hz keyframe dicts per nuPlan log (reference
navsim-data.md §2). Read with a restricted unpickler and checked key by key."""

from __future__ import annotations

import numpy as np

from . import safe_pickle
from .errors import ExportError, SkipScene
from .se2 import Pose, quaternion_yaw

MAX_LOG_BYTES = 2 << 30
KEYFRAME_PERIOD_US = 500_000
# Keyframes more than this off the 0.5 s grid break the window (OpenScene skips frames with
# missing sensor files, so consecutive entries can be 1 s or more apart).
KEYFRAME_TOLERANCE_US = 60_000
# navsim's v1.1 scene: 4 history keyframes (t-1.5 .. t) and 10 future (t+0.5 .. t+5.0).
HISTORY_KEYFRAMES = 3
FUTURE_KEYFRAMES = 10

REQUIRED_KEYS = ("token", "timestamp", "log_name", "map_location", "roadblock_ids", "ego2global_translation", "ego2global_rotation",
                 "ego_dynamic_state", "driving_command", "cams")
COMMANDS = ("left", "straight", "right", "unknown")
AGENT_KINDS = ("vehicle", "pedestrian", "bicycle", "traffic_cone", "barrier", "czone_sign", "generic_object")


def _vector(frame, key, n, where):
    try:
        v = np.asarray(frame[key], dtype=np.float64).reshape(-1)
    except Exception as e:
        raise ExportError(f"{where}: field `{key}`: expected {n} numbers: {e}") from e
    if v.shape != (n,) or not np.all(np.isfinite(v)):
        raise ExportError(f"{where}: field `{key}`: expected {n} finite numbers, got {frame[key]!r}")
    return v


def load_log(path: str) -> list[dict]:
    frames = safe_pickle.load_file(path, MAX_LOG_BYTES)
    if not isinstance(frames, list) or not frames:
        raise ExportError(f"{path}: expected a non-empty list of frame dicts (an OpenScene log), got {type(frames).__name__}")
    for i, f in enumerate(frames):
        where = f"{path}: frame {i}"
        if not isinstance(f, dict):
            raise ExportError(f"{where}: expected a dict, got {type(f).__name__}")
        missing = [k for k in REQUIRED_KEYS if k not in f]
        if missing:
            raise ExportError(f"{where} (token {f.get('token', '?')}): missing keys {missing}")
        where = f"{path}: token {f['token']}"
        if not isinstance(f["timestamp"], (int, np.integer)):
            raise ExportError(f"{where}: field `timestamp`: expected integer microseconds, got {f['timestamp']!r}")
        _vector(f, "ego2global_translation", 3, where)
        _vector(f, "ego2global_rotation", 4, where)
        _vector(f, "ego_dynamic_state", 4, where)
        _vector(f, "driving_command", 4, where)
    stamps = [int(f["timestamp"]) for f in frames]
    if any(b <= a for a, b in zip(stamps, stamps[1:])):
        raise ExportError(f"{path}: field `timestamp`: frames are not in increasing time order")
    return frames


def ego_pose(frame) -> Pose:
    t = np.asarray(frame["ego2global_translation"], dtype=np.float64).reshape(-1)
    q = np.asarray(frame["ego2global_rotation"], dtype=np.float64).reshape(-1)
    return Pose(float(t[0]), float(t[1]), quaternion_yaw(*q))


def command(frame, where: str) -> str:
    one_hot = np.asarray(frame["driving_command"], dtype=np.float64).reshape(-1)
    if one_hot.max() <= 0:
        raise ExportError(f"{where}: field `driving_command`: {one_hot.tolist()} has no set entry (expected a one-hot of 4)")
    return COMMANDS[int(np.argmax(one_hot))]


def window(frames: list[dict], index: int, log: str) -> list[dict]:
    """Keyframes t-1.5 … t+5.0 around `frames[index]`, checked to lie on the 0.5 s grid."""
    lo, hi = index - HISTORY_KEYFRAMES, index + FUTURE_KEYFRAMES
    token = frames[index]["token"]
    if lo < 0 or hi >= len(frames):
        raise SkipScene("short log", f"{log}: token {token}: needs {HISTORY_KEYFRAMES} keyframes before and {FUTURE_KEYFRAMES} after")
    t = int(frames[index]["timestamp"])
    out = frames[lo:hi + 1]
    for k, f in enumerate(out, start=-HISTORY_KEYFRAMES):
        off = int(f["timestamp"]) - t - k * KEYFRAME_PERIOD_US
        if abs(off) > KEYFRAME_TOLERANCE_US:
            raise SkipScene("keyframe gap", f"{log}: token {token}: keyframe {k:+d} is {off / 1000:.0f} ms off the 0.5 s grid (a skipped frame)")
    return out


def qualifies(frames: list[dict], index: int) -> bool:
    """Whether the frame has navsim's 2 s of history and 5 s of future (and a route)."""
    try:
        window(frames, index, "")
    except SkipScene:
        return False
    return bool(frames[index]["roadblock_ids"])


def annotations(frame, where: str):
    """The keyframe's boxes: (track tokens, names, boxes (N, 7), velocities (N, 2)), ego frame."""
    anns = frame.get("anns")
    if anns is None:
        return [], [], np.zeros((0, 7)), np.zeros((0, 2))
    try:
        boxes = np.asarray(anns["gt_boxes"], dtype=np.float64).reshape(-1, 7)
        vel = np.asarray(anns["gt_velocity_3d"], dtype=np.float64).reshape(-1, 3)[:, :2]
        names = [str(n) for n in anns["gt_names"]]
        tracks = [str(t) for t in anns["track_tokens"]]
    except Exception as e:
        raise ExportError(f"{where}: field `anns`: expected gt_boxes (N, 7), gt_velocity_3d (N, 3), gt_names, track_tokens: {e}") from e
    if not (len(boxes) == len(vel) == len(names) == len(tracks)):
        raise ExportError(f"{where}: field `anns`: gt_boxes, gt_velocity_3d, gt_names and track_tokens differ in length")
    bad = [n for n in names if n not in AGENT_KINDS]
    if bad:
        raise ExportError(f"{where}: field `anns.gt_names`: {bad[0]!r} is not one of {AGENT_KINDS}")
    vel = np.where(np.isfinite(vel), vel, 0.0)  # static objects carry NaN velocities in some logs
    if not np.all(np.isfinite(boxes)):
        raise ExportError(f"{where}: field `anns.gt_boxes`: not all finite")
    return tracks, names, boxes, vel

