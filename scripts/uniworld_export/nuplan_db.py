"""nuPlan SQLite logs (reference navsim-data.md §3): the log row, the CAM_F0 camera row, its
10 Hz images and the ego poses around a keyframe. Opened read-only; tokens are 8-byte blobs."""

from __future__ import annotations

import os
import sqlite3

import numpy as np

from . import safe_pickle
from .errors import ExportError
from .se2 import quaternion_yaw

CHANNEL = "CAM_F0"


class LogDb:
    def __init__(self, path: str):
        if not os.path.isfile(path):
            raise ExportError(f"{path}: nuPlan log database not found")
        self.path = path
        try:
            self.db = sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=10)
            self.db.execute("SELECT count(*) FROM sqlite_master").fetchone()
        except sqlite3.Error as e:
            raise ExportError(f"{path}: not a readable SQLite database: {e}") from e

    def close(self):
        self.db.close()

    def _query(self, sql: str, args=(), what: str = "") -> list[tuple]:
        try:
            return self.db.execute(sql, args).fetchall()
        except sqlite3.Error as e:
            raise ExportError(f"{self.path}: {what or sql.split()[0]}: {e} (expected nuPlan's schema)") from e

    def log(self) -> dict:
        rows = self._query("SELECT token, location, map_version, logfile FROM log", what="table `log`")
        if len(rows) != 1:
            raise ExportError(f"{self.path}: table `log`: {len(rows)} rows, expected 1")
        token, location, map_version, logfile = rows[0]
        return {"token": bytes(token), "location": location, "map_version": map_version, "logfile": logfile}

    def camera(self, log_token: bytes) -> dict:
        rows = self._query(
            "SELECT token, translation, rotation, intrinsic, distortion, width, height FROM camera WHERE channel = ? AND log_token = ?",
            (CHANNEL, log_token),
            what="table `camera`",
        )
        if len(rows) != 1:
            raise ExportError(f"{self.path}: table `camera`: {len(rows)} rows for channel {CHANNEL}, expected 1")
        token, tr, rot, k, dist, w, h = rows[0]
        where = f"{self.path}: table `camera` ({CHANNEL})"
        translation = _array(tr, (3,), f"{where}: column `translation`")
        intrinsic = _array(k, (3, 3), f"{where}: column `intrinsic`")
        if not (isinstance(w, int) and isinstance(h, int) and 0 < w <= 8192 and 0 < h <= 8192):
            raise ExportError(f"{where}: columns `width`, `height`: {w}x{h}, expected positive pixel counts")
        if intrinsic[0, 0] <= 0 or intrinsic[1, 1] <= 0:
            raise ExportError(f"{where}: column `intrinsic`: fx and fy must be positive")
        return {"token": bytes(token), "translation": translation, "intrinsic": intrinsic, "width": w, "height": h}

    def images(self, camera_token: bytes, t0_us: int, t1_us: int) -> list[tuple[str, str, int]]:
        """(image token hex, filename_jpg, timestamp) of the camera's images in [t0, t1], by time."""
        rows = self._query(
            "SELECT token, filename_jpg, timestamp FROM image WHERE camera_token = ? AND timestamp BETWEEN ? AND ? ORDER BY timestamp",
            (camera_token, t0_us, t1_us),
            what="table `image`",
        )
        return [(bytes(t).hex(), f, int(ts)) for t, f, ts in rows]

    def ego_poses(self, log_token: bytes, t0_us: int, t1_us: int) -> np.ndarray:
        """Rows (timestamp, x, y, heading, vx, vy, ax, ay) of the rear axle in [t0, t1], by time."""
        rows = self._query(
            "SELECT timestamp, x, y, qw, qx, qy, qz, vx, vy, acceleration_x, acceleration_y FROM ego_pose "
            "WHERE log_token = ? AND timestamp BETWEEN ? AND ? ORDER BY timestamp",
            (log_token, t0_us, t1_us),
            what="table `ego_pose`",
        )
        out = np.array([[ts, x, y, quaternion_yaw(qw, qx, qy, qz), vx, vy, ax, ay] for ts, x, y, qw, qx, qy, qz, vx, vy, ax, ay in rows],
                       dtype=np.float64).reshape(-1, 8)
        if not np.all(np.isfinite(out)):
            raise ExportError(f"{self.path}: table `ego_pose`: non-finite values between {t0_us} and {t1_us}")
        return out


def _array(blob, shape, where: str) -> np.ndarray:
    value = safe_pickle.loads(bytes(blob), where, lists_for_unknown=True)
    try:
        a = np.asarray(value, dtype=np.float64)
    except Exception as e:
        raise ExportError(f"{where}: expected numbers of shape {shape}: {e}") from e
    if a.shape != shape or not np.all(np.isfinite(a)):
        raise ExportError(f"{where}: expected finite numbers of shape {shape}, got {a.shape}")
    return a
