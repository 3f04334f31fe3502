"""Planar poses: quaternion -> yaw, the scene frame (rear axle at t, heading 0), interpolation.

Conventions as NAVSIM/nuPlan: x forward, y left, heading CCW in radians, wrapped to [-pi, pi).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def wrap(angle):
    """Wraps radians to [-pi, pi) (elementwise for arrays)."""
    return (np.asarray(angle) + math.pi) % (2.0 * math.pi) - math.pi


def quaternion_yaw(w: float, x: float, y: float, z: float) -> float:
    """Yaw of a [w, x, y, z] quaternion, as pyquaternion's yaw_pitch_roll[0] (navsim's heading)."""
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def yaw_quaternion(yaw: float) -> list[float]:
    """The [w, x, y, z] quaternion of a pure rotation about z."""
    return [math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0)]


def rotate(angle: float, v):
    """Rotates 2-vectors (..., 2) by `angle`."""
    c, s = math.cos(angle), math.sin(angle)
    v = np.asarray(v, dtype=np.float64)
    return np.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], axis=-1)


@dataclass(frozen=True)
class Pose:
    x: float
    y: float
    heading: float

    def compose(self, local):
        """Local (x, y[, heading]) in this pose's frame -> global."""
        local = np.asarray(local, dtype=np.float64)
        xy = rotate(self.heading, local[..., :2]) + [self.x, self.y]
        if local.shape[-1] == 2:
            return xy
        return np.concatenate([xy, (local[..., 2:3] + self.heading)], axis=-1)


@dataclass(frozen=True)
class SceneFrame:
    """The scene frame: origin at the current rear axle, x along its heading."""

    origin: Pose

    def point(self, xy):
        """Global points (..., 2) -> scene frame."""
        return rotate(-self.origin.heading, np.asarray(xy, dtype=np.float64) - [self.origin.x, self.origin.y])

    def heading(self, h):
        return wrap(np.asarray(h, dtype=np.float64) - self.origin.heading)

    def vector(self, v):
        """Global vectors (velocities) -> scene frame."""
        return rotate(-self.origin.heading, v)

    def pose(self, x: float, y: float, h: float) -> list[float]:
        p = self.point([x, y])
        return [float(p[0]), float(p[1]), float(self.heading(h))]


def interpolate(times, sample_times, samples, heading_column: int | None = None):
    """Linear interpolation of sampled rows (n, k) at `times`; the heading column is unwrapped
    before and wrapped after (as navsim's StateInterpolator). Times outside the samples' span
    give NaN rows: the caller decides whether that is an error or an unobserved state."""
    sample_times = np.asarray(sample_times, dtype=np.float64)
    samples = np.array(samples, dtype=np.float64, ndmin=2)
    if heading_column is not None:
        samples[:, heading_column] = np.unwrap(samples[:, heading_column])
    times = np.asarray(times, dtype=np.float64)
    out = np.full((len(times), samples.shape[1]), np.nan)
    inside = (times >= sample_times[0]) & (times <= sample_times[-1])
    for k in range(samples.shape[1]):
        out[inside, k] = np.interp(times[inside], sample_times, samples[:, k])
    if heading_column is not None:
        out[:, heading_column] = wrap(out[:, heading_column])
    return out


def nearest(sorted_times, wanted: float) -> int:
    """Index of the entry of `sorted_times` nearest to `wanted` (the earlier one on a tie)."""
    sorted_times = np.asarray(sorted_times)
    if len(sorted_times) == 0:
        raise ValueError("no times to choose from")
    i = int(np.searchsorted(sorted_times, wanted))
    if i == 0:
        return 0
    if i == len(sorted_times):
        return len(sorted_times) - 1
    return i - 1 if wanted - sorted_times[i - 1] <= sorted_times[i] - wanted else i
