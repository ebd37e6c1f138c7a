"""Evaluation as resumable jobs: one (task, mode, prompt) per job, run in parallel processes, each job's
records written to its own JSON file the moment it finishes.

A killed evaluation loses only the jobs that were running; rerunning the same command skips every job whose
file exists. Every job is seeded from its own fields alone, so the records do not depend on which worker
ran it or in which order, and ``load_records`` builds the same results from the same files.
"""
from __future__ import annotations

import json
import multiprocessing as mp
import re
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Iterable, Sequence

from tqdm.auto import tqdm

from ..data.format import write_json_atomic
from ..errors import FlowDPTError
from ..tasks import Task


@dataclass(frozen=True)
class EvalJob:
    """``prompt_task`` is the task whose data builds an offline prompt (itself by default; another task of the
    same group measures how much the model reads its context)."""

    task: str
    mode: str                       # online | offline
    episodes: int
    seeds: int
    prompt_size: int = 0            # offline only
    prompt_source: str = "dataset"  # dataset (the history's last, demonstrator, transitions) | demonstrator
    prompt_task: str = ""           # "" : the task itself
    label: str = ""                 # a name for the condition, e.g. "own" / "other" / "empty"

    def __post_init__(self):
        if self.mode not in ("online", "offline"):
            raise FlowDPTError(f"job for {self.task!r}: mode must be 'online' or 'offline', got {self.mode!r}")
        if self.mode == "offline" and self.prompt_size < 1:
            raise FlowDPTError(f"offline job for {self.task!r} needs prompt_size >= 1, got {self.prompt_size}")

    @property
    def key(self) -> str:
        """A file-name-safe, unique name for the job."""
        parts = [self.mode, self.label or "-", self.task]
        if self.mode == "offline":
            parts += [f"p{self.prompt_size}", self.prompt_source, self.prompt_task or "self"]
        parts += [f"e{self.episodes}", f"s{self.seeds}"]
        return re.sub(r"[^A-Za-z0-9._=-]+", "_", "__".join(parts))


def other_task(task: Task, pool: Sequence[Task]) -> Task | None:
    """Another task of the same group for the wrong-prompt control: the one half-way round the group's sorted
    list, so that it is as unlike this one as the group's naming allows (neighbours are often similar)."""
    same = sorted((t for t in pool if t.group == task.group and t.obs_dim == task.obs_dim
                   and t.action_dim == task.action_dim), key=lambda t: t.name)
    if len(same) < 2:
        return None
    names = [t.name for t in same]
    return same[(names.index(task.name) + len(same) // 2) % len(same)]


def job_path(out_dir: str | Path, job: EvalJob) -> Path:
    return Path(out_dir) / "jobs" / f"{job.key}.json"


def run_job(agent, job: EvalJob, data: str | None, seed0: int = 0, plugins: tuple[str, ...] = ()) -> list[dict]:
    """The per-episode records of one job (see ``evaluate.records_from_returns``)."""
    from ..tasks import get_task
    from .evaluate import anchors, make_prompt
    from .rollout import records_from_returns, run_episodes
    task = get_task(job.task)
    r, d = anchors(agent.metadata[job.task], job.task)
    prompt, extra = None, {"mode": job.mode, "condition": job.label or job.mode}
    if job.mode == "offline":
        src = job.prompt_task or job.task
        prompt = make_prompt(job.prompt_source, src, job.prompt_size, data, seed0)
        extra.update(prompt_size=job.prompt_size, prompt_task=src)
    returns = run_episodes(agent, task, job.episodes, job.seeds, prompt=prompt, seed0=seed0, plugins=plugins)
    return records_from_returns(task, returns, r, d, **extra)


# ---------------------------------------------------------------------------------------- worker side
_AGENT = None


def _init_worker(checkpoint: str, device: str, seed: int, plugins: tuple[str, ...], threads: int,
                 steps: int | None = None) -> None:
    global _AGENT
    import torch
    from ..inference import Agent
    from ..tasks import load_plugins
    if threads:
        torch.set_num_threads(threads)
    load_plugins(plugins)
    _AGENT = Agent.load(checkpoint, device=device, seed=seed, steps=steps)


def _work(job: EvalJob, out_dir: str, data: str | None, seed0: int, plugins: tuple[str, ...]) -> str:
    recs = run_job(_AGENT, job, data, seed0, plugins)
    write_json_atomic(job_path(out_dir, job), {"job": asdict(job), "records": recs})
    return job.key


def _cost(job: EvalJob) -> float:
    from ..tasks import get_task
    t = get_task(job.task)
    return job.episodes * job.seeds * float(t.episode_length or 1000)


def run_jobs(checkpoint: str | Path, jobs: Sequence[EvalJob], out_dir: str | Path, *, workers: int = 1,
             data: str | Path | None = None, device: str = "auto", seed0: int = 0,
             plugins: tuple[str, ...] = (), progress: bool = True, steps: int | None = None) -> dict[str, int]:
    """Run every job whose result file is missing. Returns {"done": n, "skipped": n}. ``steps``: Heun steps
    (None: the checkpoint's)."""
    out_dir = Path(out_dir)
    (out_dir / "jobs").mkdir(parents=True, exist_ok=True)
    keys = [j.key for j in jobs]
    if len(set(keys)) != len(keys):
        raise FlowDPTError("evaluation jobs must be distinct; got duplicates: "
                           f"{sorted({k for k in keys if keys.count(k) > 1})[:3]}")
    todo = [j for j in jobs if not _valid(job_path(out_dir, j))]
    todo.sort(key=_cost, reverse=True)  # longest first, so the last job to finish is a short one
    data = str(data) if data else None
    bar = tqdm(total=len(todo), desc="eval", unit="job", disable=not progress)
    if workers <= 1 or len(todo) <= 1:
        _init_worker(str(checkpoint), device, seed0, plugins, threads=0, steps=steps)
        for j in todo:
            _work(j, str(out_dir), data, seed0, plugins)
            bar.update()
    else:
        failed = _run_pool(todo, str(checkpoint), str(out_dir), data, device, seed0, plugins, workers, bar, steps)
        if failed:
            bar.close()
            lines = "; ".join(f"{k}: {e}" for k, e in sorted(failed.items())[:3])
            raise FlowDPTError(f"{len(failed)} of {len(todo)} evaluation job(s) failed ({lines}{'; ...' if len(failed) > 3 else ''}); "
                               f"the other jobs' results are kept, rerun the same command to retry the failed ones")
    bar.close()
    return {"done": len(todo), "skipped": len(jobs) - len(todo)}


def _run_pool(todo: list[EvalJob], checkpoint: str, out_dir: str, data: str | None, device: str, seed0: int,
              plugins: tuple[str, ...], workers: int, bar, steps: int | None = None,
              restarts: int = 3) -> dict[str, str]:
    """Run the jobs in spawned workers; returns {job key: error} for the jobs that failed. A job that raises is
    reported and the others go on. A worker that dies (a simulator's segfault) breaks the pool: a new pool
    takes the jobs that have no result yet, up to ``restarts`` times."""
    from concurrent.futures.process import BrokenProcessPool
    failed: dict[str, str] = {}
    # spawn, never fork: the parent may have run torch (training) and OpenMP does not survive a fork
    ctx = mp.get_context("spawn")
    for attempt in range(restarts + 1):
        left = [j for j in todo if j.key not in failed and not _valid(job_path(out_dir, j))]
        if not left:
            break
        broken = False
        with ProcessPoolExecutor(min(workers, len(left)), mp_context=ctx, initializer=_init_worker,
                                 initargs=(checkpoint, device, seed0, plugins, 1, steps)) as pool:
            futs = {pool.submit(_work, j, out_dir, data, seed0, plugins): j for j in left}
            for fut in as_completed(futs):
                job = futs[fut]
                try:
                    fut.result()
                except BrokenProcessPool:
                    broken = True
                    continue
                except Exception as e:  # the job's own error: report it, keep the rest going
                    failed[job.key] = f"{type(e).__name__}: {e}"
                    print(f"eval: job {job.key} failed: {type(e).__name__}: {e}", flush=True)
                bar.set_postfix_str(job.task[-28:])
                bar.update()
        if not broken:
            break
        print(f"eval: a worker died (attempt {attempt + 1}); restarting the pool for the jobs without a result",
              flush=True)
    for j in todo:
        if j.key not in failed and not _valid(job_path(out_dir, j)):
            failed[j.key] = "its worker process died (see the log above)"
    return failed


def _valid(path: Path) -> bool:
    if not path.exists():
        return False
    try:
        return "records" in json.loads(path.read_text())
    except (OSError, ValueError):
        return False  # a torn or corrupted file: the job runs again


def load_records(out_dirs: str | Path | Iterable[str | Path], jobs: Sequence[EvalJob] | None = None) -> list[dict]:
    """Records of finished jobs, in job-key order (deterministic). With ``jobs``, every one must be present:
    a missing job is an error naming it. Several directories merge the shards of a split evaluation."""
    dirs = [Path(out_dirs)] if isinstance(out_dirs, (str, Path)) else [Path(d) for d in out_dirs]
    files: dict[str, Path] = {}
    for d in dirs:
        for p in sorted((d / "jobs").glob("*.json")):
            if _valid(p):
                files.setdefault(p.stem, p)
    if jobs is not None:
        missing = [j.key for j in jobs if j.key not in files]
        if missing:
            raise FlowDPTError(f"{len(missing)} evaluation job(s) have no result in {', '.join(map(str, dirs))}, "
                               f"e.g. {missing[0]}; rerun the evaluation (it resumes) or merge the other shards")
        files = {j.key: files[j.key] for j in jobs}
    out: list[dict] = []
    for k in sorted(files):
        out += json.loads(files[k].read_text())["records"]
    return out

