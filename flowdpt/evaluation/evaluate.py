"""``flowdpt eval``: run a checkpoint on real environments and report normalised scores with IQM + CI.

Online: the context starts empty and grows FIFO across ``episodes`` episodes. Offline: a fixed prompt of
``K`` transitions (from the dataset's history of that task, or demonstrator rollouts) for each prompt size.
Anchors are the random and demonstrator scores measured at collection, stored in the checkpoint.
"""
from __future__ import annotations

import fnmatch
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from tqdm.auto import tqdm

from ..data.format import write_json_atomic
from ..errors import FlowDPTError
from ..tasks import get_task
from .jobs import EvalJob, batch_jobs, run_batch_jobs
from .scores import aggregate, group_records


def select_checkpoint_tasks(metadata: dict[str, dict], patterns: str) -> list[str]:
    pats = [p.strip() for p in patterns.split(",") if p.strip()]
    out = []
    for name, m in sorted(metadata.items()):
        for p in pats:
            if p in ("train", "test") and m.get("split") == p or p == "all" or fnmatch.fnmatchcase(name, p):
                out.append(name)
                break
    if not out:
        raise FlowDPTError(f"--tasks {patterns!r} matches no task in the checkpoint "
                           f"(it has {', '.join(sorted(metadata)[:4])}, ...)")
    return out


def anchors(meta: dict[str, Any], task: str) -> tuple[float, float]:
    r, d = meta.get("random_score"), meta.get("demonstrator_score", meta.get("expert_score"))
    if r is None or d is None:
        raise FlowDPTError(f"task {task!r} has no random_score/demonstrator_score in the checkpoint metadata; "
                           f"collect it with flowdpt collect, which measures both")
    return float(r), float(d)


PROMPT_SOURCES = ("dataset", "demonstrator")


def make_prompt(source: str, task_name: str, size: int, data: str | None, seed: int):
    from ..data.prompts import prompt_from_dataset, prompt_from_demonstrator
    if source == "dataset":
        if not data:
            raise FlowDPTError("--prompt-source dataset needs --data DIR (the dataset holding the task's history)")
        return prompt_from_dataset(data, task_name, size)
    if source == "demonstrator":
        return prompt_from_demonstrator(get_task(task_name), size, seed=10_000 + seed)
    raise FlowDPTError(f"unknown prompt source {source!r}; expected {' or '.join(map(repr, PROMPT_SOURCES))}")


def evaluate(agent, tasks: Sequence[str], mode: str = "online", episodes: int = 10, seeds: int = 5,
             prompt_sizes: Sequence[int] = (), prompt_source: str = "dataset", data: str | None = None,
             prompt_task: dict[str, str] | None = None, progress: bool = True, seed0: int = 0,
             batch_tasks: int = 16) -> list[dict]:
    """Per-episode records, in the order of ``tasks`` x ``prompt_sizes``. ``prompt_task`` maps a task to the
    task whose data builds its prompt (to test that the model reads its context: a prompt from another task
    should hurt). Tasks of one group run ``batch_tasks`` at a time through one forward per step."""
    if mode not in ("online", "offline"):
        raise FlowDPTError(f"--mode must be 'online' or 'offline', got {mode!r}")
    if mode == "offline" and not prompt_sizes:
        raise FlowDPTError("offline evaluation needs at least one --prompt-size")
    if mode == "online":
        jobs = [EvalJob(t, "online", episodes, seeds) for t in tasks]
    else:
        jobs = [EvalJob(t, "offline", episodes, seeds, int(k), prompt_source, (prompt_task or {}).get(t, ""))
                for t in tasks for k in prompt_sizes]
    by_key: dict[str, list[dict]] = {}
    bar = tqdm(total=len(jobs), desc=f"eval {mode}", unit="task", disable=not progress)
    for batch in batch_jobs(jobs, batch_tasks):
        for job, recs in zip(batch, run_batch_jobs(agent, batch, data, seed0)):
            by_key[job.key] = recs
        bar.update(len(batch))
    bar.close()
    return [r for job in jobs for r in by_key[job.key]]


def _offline_runs(records: list[dict]) -> list[dict]:
    """One record per (task, seed, prompt size): episodes of one seed are averaged, not counted as runs."""
    by: dict[tuple, list[dict]] = {}
    for r in records:
        by.setdefault((r["task"], r["seed"], r["prompt_size"]), []).append(r)
    return [{**rs[0], "episode": 0, "raw": float(np.mean([x["raw"] for x in rs])),
             "normalized": float(np.mean([x["normalized"] for x in rs]))} for rs in by.values()]


def summarize(records: list[dict], mode: str, seed: int = 0) -> dict[str, Any]:
    x = "episode" if mode == "online" else "prompt_size"
    recs = records if mode == "online" else _offline_runs(records)
    out: dict[str, Any] = {"overall": aggregate(recs, x=x, seed=seed).to_dict(), "by_family": {}, "by_split": {}}
    for fam, rs in group_records(recs, "family").items():
        out["by_family"][fam] = aggregate(rs, x=x, seed=seed).to_dict()
    for sp, rs in group_records(recs, "split").items():
        out["by_split"][sp] = aggregate(rs, x=x, seed=seed).to_dict()
    return out


def write_results(out_dir: str | Path, records: list[dict], mode: str, config: dict[str, Any]) -> dict[str, Any]:
    """results.json and the PNG plot (IQM vs episode online, vs prompt size offline), per family."""
    from .plots import plot_offline, plot_online
    from .scores import aggregate as agg
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summary = summarize(records, mode)
    res = {"config": config, "mode": mode, "summary": summary, "records": records, "time": time.time()}
    write_json_atomic(out / "results.json", res, indent=1)
    x = "episode" if mode == "online" else "prompt_size"
    recs = records if mode == "online" else _offline_runs(records)
    curves = {fam: agg(rs, x=x).curve for fam, rs in group_records(recs, "family").items()}
    plot = plot_online if mode == "online" else plot_offline
    plot(curves, out / f"{mode}.png")
    return res
