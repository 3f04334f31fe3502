import os
import subprocess
import sys

import pytest

SCRIPTS = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
REPO = os.path.dirname(SCRIPTS)
sys.path.insert(0, SCRIPTS)
sys.path.insert(0, os.path.join(SCRIPTS, "tests"))


def uniworld_bin() -> str:
    """The uniworld binary the tests drive (built by `cargo test --release` / `cargo build --release`)."""
    path = os.environ.get("UNIWORLD_BIN", os.path.join(REPO, "target", "release", "uniworld"))
    if not os.path.isfile(path):
        pytest.fail(f"{path} not found: build it first (cargo build --release) or set UNIWORLD_BIN")
    return path


def run_uniworld(*args, check=True) -> subprocess.CompletedProcess:
    r = subprocess.run([uniworld_bin(), *args], capture_output=True, text=True, timeout=900)
    if check and r.returncode != 0:
        raise AssertionError(f"uniworld {' '.join(args)} failed ({r.returncode}):\n{r.stderr}")
    return r


@pytest.fixture(scope="session")
def synth_scenes(tmp_path_factory):
    """Synthetic scenes (truth) by seed, written by `uniworld synth`."""
    root = tmp_path_factory.mktemp("synth")
    out = {}
    for seed in (3, 4, 7):
        run_uniworld("synth", "--seed", str(seed), "--out", str(root))
    for name in sorted(os.listdir(root)):
        out[name] = os.path.join(root, name)
    return out
