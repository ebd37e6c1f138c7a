"""A reused evaluation folder never yields another run's results: each result file holds the checkpoint's
checksum and the run's settings (``run_identity``); a file of another identity is rerun, and ``load_records``
never merges two identities."""
from __future__ import annotations

import json
import shutil

import pytest

from flowdpt.errors import FlowDPTError
from flowdpt.evaluation.conditions import condition_jobs
from flowdpt.evaluation.jobs import job_path, load_records, run_jobs

TASKS = ["point-goal/angle-004.5", "linear-lqr/sys-002"]


def _jobs():
    return condition_jobs(TASKS, ("online", "empty"), prompt_size=0, episodes=1, seeds=2)


def _raw(records):
    return sorted((r["task"], r["condition"], r["seed"], r["episode"], r["raw"]) for r in records)


@pytest.mark.parametrize("change", ["checkpoint", "seed", "steps"])
def test_a_reused_folder_reruns_what_another_checkpoint_or_setting_made(tiny_run, tmp_path, capsys, change):
    """The reused-folder table: after an evaluation of A into DIR, evaluating B (another checkpoint, seed or
    Heun step count) into DIR reports exactly what B gives in a fresh folder, and says it reran A's files."""
    older = sorted((tiny_run.out / "checkpoints").glob("step-*"))[0]
    assert older != tiny_run.ckpt
    a = dict(checkpoint=older, seed0=0, steps=None)
    b = {"checkpoint": dict(a, checkpoint=tiny_run.ckpt), "seed": dict(a, seed0=1), "steps": dict(a, steps=4)}[change]
    jobs = _jobs()
    common = dict(device="cpu", progress=False)
    run_jobs(a["checkpoint"], jobs, tmp_path / "reused", seed0=a["seed0"], steps=a["steps"], **common)
    first = load_records(tmp_path / "reused", jobs)
    capsys.readouterr()
    res = run_jobs(b["checkpoint"], jobs, tmp_path / "reused", seed0=b["seed0"], steps=b["steps"], **common)
    assert res["done"] == len(jobs) and res["skipped"] == 0
    assert f"{len(jobs)} result(s) in" in capsys.readouterr().out
    run_jobs(b["checkpoint"], jobs, tmp_path / "fresh", seed0=b["seed0"], steps=b["steps"], **common)
    reused, fresh = load_records(tmp_path / "reused", jobs), load_records(tmp_path / "fresh", jobs)
    assert _raw(reused) == _raw(fresh)
    assert _raw(reused) != _raw(first)  # the change matters, so a reuse would have been seen
    # the same run again reuses its own results: nothing is rerun
    assert run_jobs(b["checkpoint"], jobs, tmp_path / "reused", seed0=b["seed0"], steps=b["steps"],
                    **common)["done"] == 0


def test_records_of_two_identities_are_never_merged(tiny_run, tmp_path):
    """A folder holding results of two checkpoints (a shard copied in from another evaluation) is refused by
    name; with an identity, only its files count."""
    older = sorted((tiny_run.out / "checkpoints").glob("step-*"))[0]
    jobs = _jobs()
    a = run_jobs(older, jobs[:1], tmp_path / "a", device="cpu", progress=False)
    b = run_jobs(tiny_run.ckpt, jobs[1:], tmp_path / "b", device="cpu", progress=False)
    (tmp_path / "a" / "jobs").mkdir(exist_ok=True)
    for j in jobs[1:]:
        shutil.copy(job_path(tmp_path / "b", j), job_path(tmp_path / "a", j))
    with pytest.raises(FlowDPTError, match="were made with another checkpoint"):
        load_records(tmp_path / "a", jobs)
    assert len(load_records(tmp_path / "a", jobs[:1], identity=a["identity"])) == 2
    with pytest.raises(FlowDPTError, match="have no result"):
        load_records(tmp_path / "a", jobs, identity=b["identity"])
    stored = json.loads(job_path(tmp_path / "a", jobs[0]).read_text())["identity"]
    assert stored == a["identity"] and stored["checkpoint"] != b["identity"]["checkpoint"]


def test_dataset_prompts_rerun_once_their_task_is_collected_again(tiny_run, tmp_path, capsys):
    """The reused-folder table's data row: offline jobs whose prompts come from the dataset carry the data's
    identity, so after their task is collected again with other settings (``collect --overwrite``, another
    seed) the same folder reruns them and reports what a fresh folder reports."""
    from flowdpt.collection import CollectConfig, collect
    data = tmp_path / "data"
    shutil.copytree(tiny_run.data, data)
    task = "linear-lqr/sys-002"
    jobs = condition_jobs([task], ("own",), prompt_size=32, episodes=1, seeds=2, prompt_source="dataset")
    common = dict(data=data, device="cpu", progress=False)
    run_jobs(tiny_run.ckpt, jobs, tmp_path / "reused", **common)
    first = load_records(tmp_path / "reused", jobs)
    meta = json.loads((data / "linear-lqr" / "sys-002" / "sys-002.json").read_text())["collection"]
    collect(task, data, CollectConfig(episodes=meta["episodes"], score_episodes=meta["score_episodes"],
                                      seed=meta["seed"] + 1, workers=1), progress=False, overwrite=True)
    capsys.readouterr()
    assert run_jobs(tiny_run.ckpt, jobs, tmp_path / "reused", **common)["done"] == len(jobs)
    assert "made with another data" in capsys.readouterr().out
    run_jobs(tiny_run.ckpt, jobs, tmp_path / "fresh", **common)
    reused, fresh = load_records(tmp_path / "reused", jobs), load_records(tmp_path / "fresh", jobs)
    assert _raw(reused) == _raw(fresh) and _raw(reused) != _raw(first)


def test_a_resumed_evaluation_removes_its_half_written_result_files(tiny_run, tmp_path):
    """A kill between a result's temp file and its rename leaves ``.<key>.json.<random>.partial``; the rerun
    removes its own jobs' temps (they are never results) and leaves another shard's jobs' alone."""
    jobs = _jobs()
    out = tmp_path / "eval"
    (out / "jobs").mkdir(parents=True)
    temps = {j.key: out / "jobs" / f".{job_path(out, j).name}.k1ll3d.partial" for j in jobs}
    for p in temps.values():
        p.write_text('{"half')
    run_jobs(tiny_run.ckpt, jobs, out, device="cpu", progress=False, shard="1/2", batch_tasks=1)
    ran = {j.key for j in jobs if job_path(out, j).exists()}
    assert 0 < len(ran) < len(jobs)  # shard 1 of 2: some jobs, not all
    assert {k for k, p in temps.items() if not p.exists()} == ran


def test_results_json_replaces_a_killed_writes_temp_file(tmp_path):
    """A kill inside results.json's atomic write leaves ``.results.json.<random>.partial``; the next write of
    the results removes it, and nothing else in the folder."""
    from flowdpt.evaluation.evaluate import write_results
    temp, other = tmp_path / ".results.json.k1ll3d.partial", tmp_path / ".online.json.k1ll3d.partial"
    for p in (temp, other):
        p.write_text('{"half')
    rec = {"task": TASKS[0], "family": "point-goal", "split": "test", "seed": 0, "episode": 1, "raw": 1.0,
           "normalized": 0.5, "mode": "online"}
    write_results(tmp_path, [rec], "online", {})
    assert (tmp_path / "results.json").exists() and not temp.exists() and other.exists()
