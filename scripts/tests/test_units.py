"""Unit tests of the exporter's pieces: SE(2) transforms, quaternion -> yaw, intrinsics scaling,
nearest-frame choice, interpolation, the restricted unpickler."""

import math
import os
import pickle

import numpy as np
import pytest

from uniworld_export import camera, safe_pickle
from uniworld_export.errors import ExportError
from uniworld_export.se2 import Pose, SceneFrame, interpolate, nearest, quaternion_yaw, wrap, yaw_quaternion


@pytest.mark.parametrize("yaw", [0.0, 0.3, -1.2, 3.0, -3.1])
def test_quaternion_yaw_round_trip(yaw):
    assert quaternion_yaw(*yaw_quaternion(yaw)) == pytest.approx(yaw, abs=1e-12)


def test_quaternion_yaw_ignores_pitch_and_roll_order():
    # 90° about z, then a small roll: the yaw (pyquaternion's yaw_pitch_roll[0]) stays 90°.
    w, x, y, z = yaw_quaternion(math.pi / 2)
    r = (math.cos(0.01), math.sin(0.01), 0.0, 0.0)  # roll about x
    q = (w * r[0] - x * r[1] - y * r[2] - z * r[3], w * r[1] + x * r[0] + y * r[3] - z * r[2],
         w * r[2] - x * r[3] + y * r[0] + z * r[1], w * r[3] + x * r[2] - y * r[1] + z * r[0])
    assert quaternion_yaw(*q) == pytest.approx(math.pi / 2, abs=1e-9)


def test_scene_frame_inverts_compose():
    origin = Pose(664_000.0, 3_997_000.0, 0.7)
    frame = SceneFrame(origin)
    local = np.array([[3.0, -1.0], [0.0, 0.0], [-20.0, 5.5]])
    assert np.allclose(frame.point(origin.compose(local)), local, atol=1e-9)
    # A vector is rotated, not translated.
    assert np.allclose(frame.vector([[math.cos(0.7), math.sin(0.7)]]), [[1.0, 0.0]], atol=1e-12)
    assert float(frame.heading(0.7 + 0.1)) == pytest.approx(0.1)
    assert float(frame.heading(0.7 + math.pi + 0.5)) == pytest.approx(-math.pi + 0.5)


def test_box_in_another_keyframe_frame():
    # A box 10 m ahead of a keyframe ego that is itself 5 m ahead of and turned 90° from the origin.
    origin = Pose(100.0, 200.0, 0.0)
    other = Pose(105.0, 200.0, math.pi / 2)
    g = other.compose([10.0, 0.0, 0.2])
    assert SceneFrame(origin).pose(*g) == pytest.approx([5.0, 10.0, math.pi / 2 + 0.2])


def test_intrinsics_scaling():
    k = [[1545.0, 0.0, 960.0], [0.0, 1545.0, 560.0], [0.0, 0.0, 1.0]]
    c = camera.scale_intrinsics(k, 1920, 1080)
    assert c == pytest.approx({"fx": 1545 * 448 / 1920, "fy": 1545 * 256 / 1080, "cx": 960 * 448 / 1920, "cy": 560 * 256 / 1080})
    d = camera.scale_intrinsics(k, 1920, 1080, to=camera.DYNAMIC_SIZE)
    assert d["fx"] == pytest.approx(c["fx"] / 2) and d["cy"] == pytest.approx(c["cy"] / 2)


def test_nearest_frame_choice():
    stamps = [0, 100, 205, 290]
    assert nearest(stamps, -50) == 0
    assert nearest(stamps, 140) == 1
    assert nearest(stamps, 160) == 2
    assert nearest(stamps, 150) == 1  # a tie goes to the earlier image
    assert nearest(stamps, 10_000) == 3
    with pytest.raises(ValueError):
        nearest([], 3)


def test_interpolation_unwraps_heading_and_marks_outside():
    t = [0.0, 1.0]
    rows = [[0.0, 0.0, math.pi - 0.1], [2.0, 4.0, -math.pi + 0.1]]
    out = interpolate([0.5, -0.1, 1.5], t, rows, heading_column=2)
    assert out[0, :2] == pytest.approx([1.0, 2.0])
    assert abs(out[0, 2]) == pytest.approx(math.pi)  # through ±pi, not through 0
    assert np.all(np.isnan(out[1])) and np.all(np.isnan(out[2]))


def test_wrap():
    assert wrap(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    assert wrap(-math.pi) == pytest.approx(-math.pi)


class _ListSubclass(list):
    pass


def test_safe_pickle_reads_numpy_and_list_subclasses():
    data = pickle.dumps({"a": np.arange(3.0), "b": [1, 2]})
    v = safe_pickle.loads(data, "x")
    assert np.array_equal(v["a"], [0.0, 1.0, 2.0]) and v["b"] == [1, 2]
    v = safe_pickle.loads(pickle.dumps(_ListSubclass([1.0, 2.0, 3.0])), "camera.translation", lists_for_unknown=True)
    assert v == [1.0, 2.0, 3.0] and type(v) is list


def test_safe_pickle_refuses_code():
    evil = pickle.dumps(os.system)  # a global outside the allowed set
    with pytest.raises(ExportError, match="refusing to load"):
        safe_pickle.loads(evil, "log.pkl")


def test_safe_pickle_bounds_file_size(tmp_path):
    p = tmp_path / "big.pkl"
    p.write_bytes(pickle.dumps(list(range(1000))))
    with pytest.raises(ExportError, match="more than"):
        safe_pickle.load_file(str(p), 100)
