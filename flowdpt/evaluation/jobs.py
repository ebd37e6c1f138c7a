"""Evaluation as resumable jobs: one (task, mode, prompt) per job, run in parallel processes, each job's
records written to its own JSON file the moment it finishes.

A killed evaluation loses only the jobs that were running; rerunning the same command skips every job whose
file exists. Every job is seeded from its own fields alone, so the records do not depend on which worker
ran it or in which order, and ``collect_results`` builds the same results from the same files.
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


def _init_worker(checkpoint: str, device: str, seed: int, plugins: tuple[str, ...], threads: int) -> None:
    global _AGENT
    import torch
    from ..inference import Agent
    from ..tasks import load_plugins
    if threads:
        torch.set_num_threads(threads)
    load_plugins(plugins)
    _AGENT = Agent.load(checkpoint, device=device, seed=seed)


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
             plugins: tuple[str, ...] = (), progress: bool = True) -> dict[str, int]:
    """Run every job whose result file is missing. Returns {"done": n, "skipped": n}."""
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
        _init_worker(str(checkpoint), device, seed0, plugins, threads=0)
        for j in todo:
            _work(j, str(out_dir), data, seed0, plugins)
            bar.update()
    else:
        # spawn, never fork: the parent may have run torch (training) and OpenMP does not survive a fork
        ctx = mp.get_context("spawn")
        with ProcessPoolExecutor(min(workers, len(todo)), mp_context=ctx, initializer=_init_worker,
                                 initargs=(str(checkpoint), device, seed0, plugins, 1)) as pool:
            futs = {pool.submit(_work, j, str(out_dir), data, seed0, plugins): j for j in todo}
            for fut in as_completed(futs):
                fut.result()
                bar.set_postfix_str(futs[fut].task[-28:])
                bar.update()
    bar.close()
    return {"done": len(todo), "skipped": len(jobs) - len(todo)}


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

