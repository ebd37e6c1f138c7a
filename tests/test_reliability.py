"""The CI subset of the reliability figures (docs/RELIABILITY.md): one SIGKILL of each of collect, train and
eval, rerun to the end and compared with an uninterrupted run, and 30 corrupted-file mutations that must all
fail with one clean line. One kill per command rather than three of train: each command resumes differently
(task directories certified by their JSON, checkpoints with RNG and sampler state, per-job result files), and
a kill of each is what can go wrong in each. The full runs are ``tests/reliability/kill_and_resume.py --kills 20``
and ``tests/reliability/fuzz_files.py --mutations 200``."""
from __future__ import annotations

import json
import shutil
import sys

import h5py
import numpy as np

from conftest import REPO

sys.path.insert(0, str(REPO / "tests" / "reliability"))
import fuzz_files  # noqa: E402
import kill_and_resume  # noqa: E402


def test_killed_collect_train_and_eval_resume_to_the_uninterrupted_result(tmp_path):
    out = tmp_path / "kill"
    sizes = kill_and_resume.Sizes(episodes=60, steps=60, save_every=5)
    res = kill_and_resume.run_kills(1, seed=0, out=out, sizes=sizes, progress=False)
    for name in ("collect", "train", "eval"):
        r = res[name]
        assert r["kills"] == 1 and r["lost_or_corrupted"] == 0 and not r["problems"], (name, r)
    # the comparisons can fail: one changed value in a copy of the reference dataset, one changed weight in
    # a copy of the reference run, one changed record in a copy of the reference evaluation are all reported
    ref = out / "ref"
    data = tmp_path / "data-copy"
    shutil.copytree(ref / "collect", data)
    h5 = sorted(data.rglob("*.h5"))[0]
    with h5py.File(h5, "r+") as f:
        g = sorted(f)[0]
        r = f[g]["reward"][()]
        r[3] += np.float32(1e-3)
        f[g]["reward"][...] = r
    assert any("array differs" in d for d in kill_and_resume.compare_datasets(ref / "collect", data))
    run = tmp_path / "run-copy"
    shutil.copytree(ref / "train", run)
    from safetensors.torch import load_file, save_file
    from flowdpt.training.checkpoint import resolve_checkpoint
    st = resolve_checkpoint(run) / "model.safetensors"
    sd = load_file(st)
    k = sorted(sd)[0]
    sd[k] = sd[k].clone()
    sd[k].view(-1)[0] = sd[k].view(-1)[0].item() + 1e-6
    save_file(sd, st)
    assert "model.safetensors: weights differ" in kill_and_resume.compare_runs(ref / "train", run)
    ev = tmp_path / "eval-copy"
    shutil.copytree(ref / "eval", ev)
    job = sorted((ev / "jobs").glob("*.json"))[0]
    j = json.loads(job.read_text())
    j["records"][0]["raw"] += 1.0
    job.write_text(json.dumps(j))
    assert f"jobs/{job.name}: records differ" in kill_and_resume.compare_evals(ref / "eval", ev)


def test_thirty_corrupted_files_each_fail_with_one_clean_line(tmp_path):
    s = fuzz_files.run_fuzz(30, seed=0, out=tmp_path / "fuzz", timeout=120, progress=False)
    assert s["mutations"] == 30 and s["checks"] >= 45
    assert s["escaped"] == 0, s["escapes"]
    assert len(s["per_kind"]) >= 30  # the first pass goes through every kind once
