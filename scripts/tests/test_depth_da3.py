"""scripts/depth_da3.py against a stand-in `depth_anything_3` package (the real one and its
weights are not installable here): the PNG encoding, the metric conversion of DA3METRIC, the
refusal of relative models, and the provenance entry."""

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
from PIL import Image

from conftest import SCRIPTS

STUB = textwrap.dedent('''
    import numpy as np

    class _Prediction:
        def __init__(self, depth):
            self.depth = depth

    class DepthAnything3:
        @classmethod
        def from_pretrained(cls, name):
            m = cls()
            m.name = name
            return m

        def to(self, device):
            return self

        def inference(self, images, process_res=504):
            w, h = images[0].size
            # A ramp: 5 m at the top row to 50 m at the bottom, at half resolution.
            d = np.linspace(5.0, 50.0, h // 2)[:, None].repeat(w // 2, axis=1)
            return _Prediction(d[None].astype(np.float32))
''')


def scene(tmp_path):
    d = tmp_path / "scene"
    (d / "frames").mkdir(parents=True)
    (d / "scene.json").write_text(json.dumps({"camera": {"fx": 300.0}}))
    for i in range(60):
        Image.new("RGB", (448, 256), (i, 0, 0)).save(d / "frames" / f"rgb_{i:02d}.png")
    return d


def run(tmp_path, *args):
    stub = tmp_path / "stub" / "depth_anything_3"
    stub.mkdir(parents=True, exist_ok=True)
    (stub / "__init__.py").write_text("")
    (stub / "api.py").write_text(STUB)
    env = dict(os.environ, PYTHONPATH=str(tmp_path / "stub"))
    return subprocess.run([sys.executable, os.path.join(SCRIPTS, "depth_da3.py"), *args], capture_output=True, text=True, env=env,
                          timeout=300)


def test_metric_model_writes_metres(tmp_path):
    d = scene(tmp_path)
    r = run(tmp_path, "--scenes", str(d), "--device", "cpu")
    assert r.returncode == 0, r.stderr
    depth = np.asarray(Image.open(d / "frames" / "depth_07.png")).astype(np.float64) / 256
    assert depth.shape == (256, 448)
    assert abs(depth[2, 100] - 5.0) < 0.5 and abs(depth[-3, 100] - 50.0) < 1.0
    assert not list((d / "frames").glob(".*partial"))
    assert json.loads((d / "provenance.json").read_text())["depth_model"] == "depth-anything/DA3NESTED-GIANT-LARGE"


def test_da3metric_is_scaled_by_focal(tmp_path):
    d = scene(tmp_path)
    r = run(tmp_path, "--scenes", str(d), "--model", "depth-anything/DA3METRIC-LARGE", "--device", "cpu")
    assert r.returncode == 0, r.stderr
    depth = np.asarray(Image.open(d / "frames" / "depth_00.png")).astype(np.float64) / 256
    # metres = fx at the processed (half) resolution x output / 300 = 150 x 5 / 300 at the top.
    assert abs(depth[2, 100] - 2.5) < 0.3


def test_relative_model_refused_and_missing_package_named(tmp_path):
    d = scene(tmp_path)
    r = run(tmp_path, "--scenes", str(d), "--model", "depth-anything/DA3-LARGE")
    assert r.returncode == 2 and "not a metric DA3 model" in r.stderr
    r = subprocess.run([sys.executable, os.path.join(SCRIPTS, "depth_da3.py"), "--scenes", str(d)], capture_output=True, text=True,
                       env={k: v for k, v in os.environ.items() if k != "PYTHONPATH"}, timeout=300)
    assert r.returncode == 1 and "Depth Anything 3 is not installed" in r.stderr
