"""The cluster example (scripts/cluster/): each task of a Slurm job array or a Kubernetes Indexed
Job runs one `uniworld eval --shard I/N`; merge.sh joins the shards and refuses a missing one."""

import json
import os
import subprocess

from conftest import SCRIPTS, uniworld_bin

CLUSTER = os.path.join(SCRIPTS, "cluster")


def task(env, **extra):
    e = {k: v for k, v in os.environ.items() if k not in ("SLURM_ARRAY_TASK_ID", "SLURM_ARRAY_TASK_COUNT", "JOB_COMPLETION_INDEX", "SHARDS")}
    e.update(env, **extra)
    return subprocess.run([os.path.join(CLUSTER, "eval_shard.sh")], capture_output=True, text=True, env=e, timeout=900)


def test_shards_from_slurm_and_kubernetes_merge_into_one_table(synth_scenes, tmp_path):
    scenes = os.path.dirname(next(iter(synth_scenes.values())))
    results = tmp_path / "results"
    base = {"SCENES": scenes, "RESULTS": str(results), "UNIWORLD": uniworld_bin()}
    r = task(base, SLURM_ARRAY_TASK_ID="0", SLURM_ARRAY_TASK_COUNT="2")
    assert r.returncode == 0, r.stderr
    r = task(base, JOB_COMPLETION_INDEX="1", SHARDS="2")
    assert r.returncode == 0, r.stderr
    shards = [json.loads((results / f"shard_{i}.json").read_text()) for i in range(2)]
    names = [{s["scene"] for s in sh["methods"][0]["scenes"]} for sh in shards]
    assert names[0] and names[1] and not names[0] & names[1], "each scene in exactly one shard"
    assert names[0] | names[1] == set(synth_scenes)

    r = subprocess.run([os.path.join(CLUSTER, "merge.sh"), str(results), "2"], capture_output=True, text=True,
                       env=dict(os.environ, UNIWORLD=uniworld_bin()), timeout=300)
    assert r.returncode == 0, r.stderr
    merged = json.loads((results / "eval.json").read_text())
    for m in merged["methods"]:
        assert {s["scene"] for s in m["scenes"]} == set(synth_scenes), m["name"]
    assert "| method |" in (results / "eval.md").read_text()

    # A shard that has not finished: merge names it instead of writing a partial table.
    r = subprocess.run([os.path.join(CLUSTER, "merge.sh"), str(results), "3"], capture_output=True, text=True,
                       env=dict(os.environ, UNIWORLD=uniworld_bin()), timeout=300)
    assert r.returncode == 1 and "shard_2.json missing" in r.stderr


def test_task_without_an_index_says_so(tmp_path):
    r = task({"SCENES": str(tmp_path), "RESULTS": str(tmp_path / "r")})
    assert r.returncode == 2 and "no shard index" in r.stderr
