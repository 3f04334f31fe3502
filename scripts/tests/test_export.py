"""End to end: a dataset fabricated in NAVSIM's and nuPlan's real layouts from synthetic scenes
whose truth is known is exported by scripts/navsim_export.py (run as a user runs it), and the
exported scene must equal the truth — poses, waypoints, intrinsics, agents, polygons, route,
frames — read in uniworld, and score as the original does."""

import json
import math
import os
import pickle
import sqlite3
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from conftest import SCRIPTS, run_uniworld
from fabricate import JITTER_US, LOG, fabricate

EXPORT = os.path.join(SCRIPTS, "navsim_export.py")


def export(fab, out, *extra, blobs=True):
    d = fab["dirs"]
    args = [sys.executable, EXPORT, "--navsim-logs", d["navsim_logs"], "--nuplan-db", d["nuplan_db"], "--maps", d["maps"], "--out", str(out)]
    if blobs:
        args += ["--nuplan-sensor-blobs", d["nuplan_blobs"]]
    return subprocess.run(args + list(extra), capture_output=True, text=True, timeout=600)


def load(path):
    with open(path) as f:
        return json.load(f)


def psnr(a, b):
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return 10 * math.log10(255.0 ** 2 / max(np.mean((a - b) ** 2), 1e-12))


@pytest.fixture(scope="module")
def exports(synth_scenes, tmp_path_factory):
    """scene name -> (fabrication, exported scene folder, exporter output)."""
    out = {}
    for name, scene_dir in synth_scenes.items():
        root = tmp_path_factory.mktemp(name)
        fab = fabricate(scene_dir, str(root / "data"))
        r = export(fab, root / "out")
        assert r.returncode == 0, r.stderr
        out[name] = (fab, str(root / "out" / fab["token"]), r, str(root / "out"))
    return out


def test_summary_counts_written_and_skipped(exports):
    for fab, _, r, out in exports.values():
        # Three keyframes have navsim's window; only one has 1.9 s of ego poses before it.
        assert "scenes written: 1; skipped: 2 (2 ego pose gap)" in r.stdout, r.stdout + r.stderr
        assert sorted(os.listdir(out)) == [fab["token"]], "no temporary folders left"


def test_exported_scene_equals_the_truth(exports):
    for name, (fab, scene_dir, _, _) in exports.items():
        truth, ex = fab["scene"], load(os.path.join(scene_dir, "scene.json"))
        assert ex["format_version"] == 2 and ex["current_frame"] == 19 and len(ex["frame_times"]) == 60
        for key in ("ego_states",):
            for i, (a, b) in enumerate(zip(truth[key], ex[key])):
                for f in ("x", "y", "vx", "vy", "ax", "ay"):
                    assert b[f] == pytest.approx(a[f], abs=1e-6), f"{name}: {key}[{i}].{f}"
                assert math.remainder(b["heading"] - a["heading"], 2 * math.pi) == pytest.approx(0, abs=1e-9)
        for key in ("waypoints", "future_trajectory"):
            assert len(ex[key]) == len(truth[key])
            for a, b in zip(truth[key], ex[key]):
                assert [b["x"], b["y"]] == pytest.approx([a["x"], a["y"]], abs=1e-6), key
                assert math.remainder(b["heading"] - a["heading"], 2 * math.pi) == pytest.approx(0, abs=1e-9)
        for f in ("fx", "fy", "cx", "cy"):
            assert ex["camera"][f] == pytest.approx(truth["camera"][f], rel=1e-12)
        assert ex["camera"]["position"] == pytest.approx(truth["camera"]["position"])
        assert ex["ego_status"]["driving_command"] == truth["ego_status"]["driving_command"]
        assert ex["ego_status"]["velocity"] == pytest.approx(truth["ego_status"]["velocity"], abs=1e-9)

        # Agents: exact at the 2 Hz keyframes (t-1.5 … t+5.0), absent before the first one.
        by_id = {a["id"]: a for a in ex["agents"]}
        assert set(by_id) == {a["id"] for a in truth["agents"]}
        for a in truth["agents"]:
            b = by_id[a["id"]]
            assert b["kind"] == "vehicle"
            assert [b["length"], b["width"], b["height"]] == pytest.approx([a["length"], a["width"], a["height"]])
            for i in range(4, 70, 5):
                s, t = b["states"][i], a["states"][i]
                assert s.get("valid", True)
                assert [s["x"], s["y"], s["vx"], s["vy"]] == pytest.approx([t["x"], t["y"], t["vx"], t["vy"]], abs=1e-6)
            assert all(s.get("valid") is False for s in b["states"][:4]), "t-1.9 … t-1.6 precede every keyframe"

        # Map: every truth polygon with its fid and points; route lanes; centreline; speed limit.
        fid = fab["fid"]
        polys = {p["id"]: p for p in ex["map"]["polygons"]}
        for p in truth["map"]["polygons"]:
            q = polys[str(fid[p["id"]])]
            assert q["kind"] == p["kind"]
            assert np.allclose(q["points"], p["points"], atol=1e-6), p["id"]
        carpark = [p for p in ex["map"]["polygons"] if p["kind"] == "carpark_area"]
        assert len(carpark) == 1 and np.allclose(carpark[0]["points"], fab["carpark"], atol=1e-6)
        back = {str(v): k for k, v in fid.items()}
        route = {back[r] for r in ex["map"]["route_lane_ids"] if r in back}
        assert route == set(truth["map"]["route_lane_ids"]), name
        # The synthetic route repeats a pose where its pieces join; the exported one does not.
        c_tr = [[p["x"], p["y"]] for p in truth["map"]["route_centerline"]]
        c_tr = [q for k, q in enumerate(c_tr) if k == 0 or q != c_tr[k - 1]]
        c_ex = [[p["x"], p["y"]] for p in ex["map"]["route_centerline"]]
        assert len(c_ex) == len(c_tr)
        assert np.allclose(c_ex, c_tr, atol=1e-6)
        assert ex["map"]["speed_limit"] == truth["map"]["speed_limit"]
        assert len(ex["map"]["lane_lines"]) >= len(truth["map"]["lane_lines"]) // 2


def test_frames_and_provenance(exports):
    fab, scene_dir, _, _ = next(iter(exports.values()))
    prov = load(os.path.join(scene_dir, "provenance.json"))
    assert prov["degraded"] == [] and prov["token"] == fab["token"] and prov["log_name"] == LOG
    offs = [f["offset_ms"] for f in prov["frames"]]
    assert offs == pytest.approx([JITTER_US[i % len(JITTER_US)] / 1000 for i in range(60)])
    assert {f["source"] for f in prov["frames"]} == {"nuplan_10hz"}
    for i in (0, 19, 59):
        rgb = Image.open(os.path.join(scene_dir, "frames", f"rgb_{i:02d}.png"))
        dyn = Image.open(os.path.join(scene_dir, "frames", f"dyn_{i:02d}.png"))
        assert rgb.size == (448, 256) and rgb.mode == "RGB" and dyn.size == (224, 128)


def test_frames_are_the_truth_frames(synth_scenes, exports):
    for name, (fab, scene_dir, _, _) in exports.items():
        for i in (0, 30, 59):
            a = Image.open(os.path.join(synth_scenes[name], "frames", f"rgb_{i:02d}.png"))
            b = Image.open(os.path.join(scene_dir, "frames", f"rgb_{i:02d}.png"))
            assert psnr(a, b) > 28, f"{name} frame {i}: {psnr(a, b):.1f} dB"


def test_uniworld_reads_scores_and_records_the_export(synth_scenes, exports, tmp_path):
    for name, (fab, scene_dir, _, _) in exports.items():
        orig = json.loads(run_uniworld("score", "--scene", synth_scenes[name], "--expert", "--json").stdout)
        got = json.loads(run_uniworld("score", "--scene", scene_dir, "--expert", "--json").stdout)
        for k in ("nc", "dac", "ttc", "comfort"):
            assert got[k] == orig[k], f"{name}: {k} {got[k]} vs {orig[k]}"
        assert got["pdms"] == pytest.approx(orig["pdms"], abs=0.02), f"{name}: {got} vs {orig}"
        assert got["reference"] == "computed PDM-Closed"
    name, (fab, scene_dir, _, _) = next(iter(exports.items()))
    rrd = tmp_path / "export.rrd"
    run_uniworld("record", "--scene", scene_dir, "--out", str(rrd))
    assert rrd.stat().st_size > 10_000


def test_allow_2hz_holds_keyframes_and_says_degraded(synth_scenes, tmp_path):
    name = next(iter(synth_scenes))
    fab = fabricate(synth_scenes[name], str(tmp_path / "data"))
    r = export(fab, tmp_path / "out", "--navsim-sensor-blobs", fab["dirs"]["navsim_blobs"], "--allow-2hz", "--tokens", fab["token"], blobs=False)
    assert r.returncode == 0, r.stderr
    prov = load(os.path.join(tmp_path / "out", fab["token"], "provenance.json"))
    assert prov["degraded"] == ["camera_2hz_held"]
    assert {f["source"] for f in prov["frames"]} == {"navsim_2hz_held"}
    # Frames t .. t+0.4 hold the keyframe at t: offsets 0, -100, …, -400 ms.
    assert [f["offset_ms"] for f in prov["frames"][19:24]] == [0, -100, -200, -300, -400]
    frames = os.path.join(tmp_path / "out", fab["token"], "frames")
    assert np.array_equal(np.asarray(Image.open(f"{frames}/rgb_20.png")), np.asarray(Image.open(f"{frames}/rgb_23.png")))
    # uniworld reads the degraded scene.
    run_uniworld("score", "--scene", os.path.join(tmp_path / "out", fab["token"]), "--expert", "--json")


def test_reprojects_a_map_stored_in_another_crs(synth_scenes, tmp_path):
    name = next(iter(synth_scenes))
    fab = fabricate(synth_scenes[name], str(tmp_path / "data"), map_crs="EPSG:4326")
    r = export(fab, tmp_path / "out", "--tokens", fab["token"])
    assert r.returncode == 0, r.stderr
    ex = load(os.path.join(tmp_path / "out", fab["token"], "scene.json"))
    polys = {p["id"]: p for p in ex["map"]["polygons"]}
    for p in fab["scene"]["map"]["polygons"]:
        assert np.allclose(polys[str(fab["fid"][p["id"]])]["points"], p["points"], atol=1e-3)


def test_bad_input_names_log_token_and_field(synth_scenes, tmp_path):
    name = next(iter(synth_scenes))
    fab = fabricate(synth_scenes[name], str(tmp_path / "data"))
    d = fab["dirs"]
    pkl = os.path.join(d["navsim_logs"], f"{LOG}.pkl")
    with open(pkl, "rb") as f:
        frames = pickle.load(f)

    # A frame without its rotation.
    broken = [dict(f) for f in frames]
    del broken[5]["ego2global_rotation"]
    with open(pkl, "wb") as f:
        pickle.dump(broken, f)
    r = export(fab, tmp_path / "o1")
    assert r.returncode == 1 and f"{LOG}.pkl" in r.stderr and fab["token"] in r.stderr and "ego2global_rotation" in r.stderr, r.stderr

    # A non-finite translation.
    broken = [dict(f) for f in frames]
    broken[5]["ego2global_translation"] = np.array([np.nan, 0.0, 0.0])
    with open(pkl, "wb") as f:
        pickle.dump(broken, f)
    r = export(fab, tmp_path / "o2")
    assert r.returncode == 1 and "ego2global_translation" in r.stderr and "finite" in r.stderr, r.stderr

    # A pickle that would run code.
    with open(pkl, "wb") as f:
        pickle.dump(os.system, f)
    r = export(fab, tmp_path / "o3")
    assert r.returncode == 1 and "refusing to load" in r.stderr, r.stderr
    with open(pkl, "wb") as f:
        pickle.dump(frames, f)

    # Unknown token.
    r = export(fab, tmp_path / "o4", "--tokens", "deadbeefdeadbeef")
    assert r.returncode == 1 and "deadbeefdeadbeef" in r.stderr, r.stderr

    # Camera frames further apart than allowed: the scene is skipped, nothing left behind.
    r = export(fab, tmp_path / "o5", "--tokens", fab["token"], "--max-frame-offset-ms", "5")
    assert r.returncode == 2 and "camera frame too far" in r.stdout + r.stderr, r.stdout + r.stderr
    assert os.listdir(tmp_path / "o5") == []

    # A DB without the ego_pose table names the file and table.
    db = os.path.join(d["nuplan_db"], f"{LOG}.db")
    con = sqlite3.connect(db)
    con.execute("DROP TABLE ego_pose")
    con.commit()
    con.close()
    r = export(fab, tmp_path / "o6", "--tokens", fab["token"])
    assert r.returncode == 1 and f"{LOG}.db" in r.stderr and "ego_pose" in r.stderr, r.stderr

    # Flags out of range.
    r = export(fab, tmp_path / "o7", "--max-frame-offset-ms", "nan")
    assert r.returncode == 2 and "--max-frame-offset-ms" in r.stderr


def test_existing_scene_is_kept_unless_forced(exports):
    fab, scene_dir, _, out = next(iter(exports.values()))
    r = export(fab, out, "--tokens", fab["token"])
    assert r.returncode == 2 and "exists" in r.stdout + r.stderr
    r = export(fab, out, "--tokens", fab["token"], "--force")
    assert r.returncode == 0 and "scenes written: 1" in r.stdout, r.stderr
