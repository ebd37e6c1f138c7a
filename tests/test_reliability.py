"""The CI subset of the reliability figures (docs/RELIABILITY.md): one SIGKILL of each of collect, train, eval,
train with DataLoader workers, data merge --move and convert from-authors, rerun to the end and compared with an
uninterrupted run, and 30 corrupted-file mutations that must all fail with one clean line. One kill per command
rather than three of train: each command resumes differently (task directories certified by their JSON,
checkpoints with RNG and sampler state, per-job result files, worker processes that die with the trainer, tasks
renamed into place, a checkpoint folder renamed over its lock's), and a kill of each is what can go wrong in each.
Left to the full runs for time: 2-process DDP, reproduce and ablate head (a minute or more per attempt here).
The full runs are ``tests/reliability/kill_and_resume.py --kills 20`` and
``tests/reliability/fuzz_files.py --mutations 200``."""
from __future__ import annotations

import json
import os
import shutil
import sys

import h5py
import numpy as np

from conftest import REPO

sys.path.insert(0, str(REPO / "tests" / "reliability"))
import fuzz_files  # noqa: E402
import kill_and_resume  # noqa: E402


KILLED = ("collect", "train", "eval", "train-workers", "merge", "convert")


def test_killed_commands_resume_to_the_uninterrupted_result(tmp_path):
    out = tmp_path / "kill"
    sizes = kill_and_resume.Sizes(episodes=60, steps=60, save_every=5, workers_steps=30, merge_tasks=8,
                                  convert_d_model=64)
    res = kill_and_resume.run_kills(1, seed=0, out=out, sizes=sizes, only=list(KILLED), progress=False)
    for name in KILLED:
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
    assert any(d.startswith("model.safetensors: weights differ") for d in kill_and_resume.compare_runs(ref / "train", run))
    ev = tmp_path / "eval-copy"
    shutil.copytree(ref / "eval", ev)
    job = sorted((ev / "jobs").glob("*.json"))[0]
    j = json.loads(job.read_text())
    j["records"][0]["raw"] += 1.0
    job.write_text(json.dumps(j))
    assert f"jobs/{job.name}: records differ" in kill_and_resume.compare_evals(ref / "eval", ev)
    # ... and a changed byte of a merged history, a lock left behind, a task left in a consumed shard
    merged = tmp_path / "merge-copy"
    shutil.copytree(ref / "merge", merged)
    h5 = sorted(merged.rglob("*.h5"))[0]
    raw = bytearray(h5.read_bytes())
    raw[-1] ^= 1
    h5.write_bytes(bytes(raw))
    (merged / ".flowdpt.lock").write_text("")
    shard = tmp_path / "shard"
    task = h5.parent.relative_to(merged)
    shutil.copytree(h5.parent, shard / task)
    diffs = kill_and_resume.compare_merges(ref / "merge", merged, shard)
    assert f"{h5.relative_to(merged)}: bytes differ" in diffs and "extra file .flowdpt.lock" in diffs
    assert f"task left in a source: {task}" in diffs
    # ... and a changed weight of the converted checkpoint
    conv = tmp_path / "convert-copy"
    shutil.copytree(ref / "convert", conv)
    st = conv / "ck" / "model.safetensors"
    sd = load_file(st)
    k = sorted(sd)[0]
    sd[k] = sd[k].clone()
    sd[k].view(-1)[0] += 1.0
    save_file(sd, st)
    assert kill_and_resume.compare_conversions(ref / "convert", conv) == [f"model.safetensors: weights differ ({k})"]


def test_a_kill_takes_the_whole_process_tree_as_a_batch_system_does(tmp_path):
    """torchrun starts each rank in a session of its own, out of reach of a kill of the process group: the
    harness's kill takes every descendant too."""
    import subprocess
    import time
    code = ("import subprocess, sys, time\n"
            "c = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)'], start_new_session=True)\n"
            "print(c.pid, flush=True)\ntime.sleep(60)\n")
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, start_new_session=True)
    child = int(p.stdout.readline())
    assert os.getpgid(child) != os.getpgid(p.pid)  # a group kill would miss it
    t = time.perf_counter()
    kill_and_resume.kill_tree(p)
    assert p.returncode == -9 and not kill_and_resume._alive(child) and time.perf_counter() - t < 10


def test_thirty_corrupted_files_each_fail_with_one_clean_line(tmp_path):
    s = fuzz_files.run_fuzz(30, seed=0, out=tmp_path / "fuzz", timeout=120, progress=False)
    assert s["mutations"] == 30 and s["checks"] >= 45
    assert s["escaped"] == 0, s["escapes"]
    assert len(s["per_kind"]) >= 30  # the first pass goes through every kind once


def test_attack_cases_write_nothing_outside_and_run_no_pickle(tmp_path, monkeypatch, capsys):
    """The CI subset of ``tests/reliability/attacks.py``: a linked output folder below the root (jobs, a task
    folder), a ``latest`` that points away, a lock linked to a victim file, an HDF5 external link and a pickle
    in place of a training state. The script counts what changed outside each case's output and the pickles
    run; the negative control shows the count can be non-zero."""
    import attacks
    monkeypatch.setenv("FLOWDPT_CACHE", str(tmp_path / "cache"))
    cases = "jobs/,a task folder,latest holds,.flowdpt.lock -> .bashrc (train),HDF5 external link,checksum kept"
    assert attacks.main(["--out", str(tmp_path / "attacks"), "--cases", cases]) == 0
    out = capsys.readouterr().out
    assert "6 attack cases: 0 file(s) written outside the output folder, 0 pickle(s) run" in out
    case = tmp_path / "control"
    (case / "out").mkdir(parents=True)
    (case / "victim").write_text("x")
    before = attacks.fingerprint(case, case / "out")
    (case / "out" / "inside").write_text("kept out of the count")
    assert attacks.fingerprint(case, case / "out") == before
    (case / "victim").write_text("y")
    assert attacks.fingerprint(case, case / "out") != before
