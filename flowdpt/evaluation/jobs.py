"""Evaluation as resumable jobs: one (task, mode, prompt) per job, run in parallel processes, each job's records
written to its own JSON file when its batch finishes. Jobs of one group and condition are batched (one forward per
step, on a CPU little dearer than one task alone), cut from the whole job list in key order, so a job's records
never depend on the worker, the order or a kill. A result file holds its identity (``run_identity``: the
checkpoint's bytes and every setting that changes the numbers); a file of another identity is rerun, never reused."""
from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import re
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np
from tqdm.auto import tqdm

from ..atomic import real_dirs, remove_temps
from ..data.format import file_sha256, write_json_atomic
from ..errors import FlowDPTError
from ..locks import exclusive
from ..shards import parse_shard, take_shard


@dataclass(frozen=True)
class EvalJob:
    """``prompt_task``: the task whose data builds an offline prompt (another task of the group measures how much
    the model reads its context); ``prompt_size=0``: the query alone, the context gain's context-free baseline.
    ``retrieval_lambda``: this job's action mix (a suite's own, chosen on its training tasks); None: the run's."""

    task: str
    mode: str                       # online | offline
    episodes: int
    seeds: int
    prompt_size: int = 0            # offline only; 0: the context stays empty (context-free)
    prompt_source: str = "demonstrator"  # demonstrator (its rollouts) | dataset (the history's last transitions)
    prompt_task: str = ""           # "" : the task itself
    label: str = ""                 # a name for the condition, e.g. "own" / "other" / "empty"
    retrieval_lambda: float | None = None  # the nearest prompt state's action mixed in (REGENT); None: the run's

    def __post_init__(self):
        if self.mode not in ("online", "offline"):
            raise FlowDPTError(f"job for {self.task!r}: mode must be 'online' or 'offline', got {self.mode!r}")
        if self.mode == "offline" and self.prompt_size < 0:
            raise FlowDPTError(f"offline job for {self.task!r} needs prompt_size >= 0 (0: empty context), "
                               f"got {self.prompt_size}")
        if self.retrieval_lambda is not None and self.retrieval_lambda < 0:
            raise FlowDPTError(f"job for {self.task!r}: retrieval_lambda must be >= 0 (0: the model alone) or "
                               f"None (the run's), got {self.retrieval_lambda}")

    @property
    def key(self) -> str:
        """A file-name-safe, unique name for the job."""
        parts = [self.mode, self.label or "-", self.task]
        if self.mode == "offline" and self.prompt_size == 0:
            parts += ["p0"]
        elif self.mode == "offline":
            parts += [f"p{self.prompt_size}", self.prompt_source, self.prompt_task or "self"]
        if self.retrieval_lambda is not None:  # None adds nothing: a job of the run's mix keeps its key
            parts += [f"l{self.retrieval_lambda:g}"]
        parts += [f"e{self.episodes}", f"s{self.seeds}"]
        return re.sub(r"[^A-Za-z0-9._=-]+", "_", "__".join(parts))


def data_identity(data: str | Path | None, jobs: Sequence[EvalJob]) -> str | None:
    """One SHA-256 over the metadata (holding the history's SHA-256) of the tasks whose histories build dataset
    prompts; None when none does. By content, not path: a copy of the data gives the same results."""
    need = {j.prompt_task or j.task for j in jobs
            if j.mode == "offline" and j.prompt_size and j.prompt_source == "dataset"}
    if not data or not need:
        return None
    from ..data.catalog import scan
    from ..data.format import metadata_path
    h = hashlib.sha256()
    for t in sorted((t for t in scan(data) if t.name in need), key=lambda t: t.name):
        h.update(t.name.encode() + b"\0" + file_sha256(metadata_path(t.task_dir)).encode())
    return h.hexdigest()


def run_identity(checkpoint: str | Path, *, seed0: int, steps: int | None, policy: str, retrieval_lambda: float,
                 prompt_select: str, device: str, batch_tasks: int, data: str | None) -> dict[str, Any]:
    """What, besides a job's own fields, decides its records: one SHA-256 over the checkpoint's weights, config
    and metadata, and the run's settings (``device`` "auto" as the device it picks; ``data``: ``data_identity``)."""
    import torch
    from ..training.checkpoint import CONFIG_FILE, META_FILE, MODEL_FILE, resolve_checkpoint
    ck = resolve_checkpoint(checkpoint)
    h = hashlib.sha256()
    for name in (MODEL_FILE, CONFIG_FILE, META_FILE):
        h.update(name.encode() + b"\0" + file_sha256(ck / name).encode())
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    return {"checkpoint": h.hexdigest(), "seed": int(seed0), "steps": steps, "policy": policy,
            "retrieval_lambda": float(retrieval_lambda), "prompt_select": prompt_select,
            "device": torch.device(device).type, "batch_tasks": int(batch_tasks), "data": data}


def _differs(a: Mapping[str, Any], b: Mapping[str, Any]) -> list[str]:
    return sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))


def job_path(out_dir: str | Path, job: EvalJob) -> Path:
    return Path(out_dir) / "jobs" / f"{job.key}.json"


def _batch_key(job: EvalJob) -> tuple:
    from ..tasks import get_task
    t = get_task(job.task)
    alone = job.key if t.params.get("env_per_process") else ""  # one simulator per process: no batching
    return (t.group, t.obs_dim, t.action_dim, job.mode, job.episodes, job.seeds, job.prompt_size,
            job.prompt_source, job.label, job.retrieval_lambda, alone)


def batch_jobs(jobs: Sequence[EvalJob], max_tasks: int = 16) -> list[list[EvalJob]]:
    """Jobs that can share one forward per step (same group and condition; suites whose simulators need a
    process each stay alone), in chunks of at most ``max_tasks``, in key order: deterministic in ``jobs``."""
    if max_tasks < 1:
        raise FlowDPTError(f"batch size must be >= 1 task, got {max_tasks}")
    by: dict[tuple, list[EvalJob]] = {}
    for j in sorted(jobs, key=lambda j: j.key):
        by.setdefault(_batch_key(j), []).append(j)
    return [js[i:i + max_tasks] for js in by.values() for i in range(0, len(js), max_tasks)]


def run_batch_jobs(agent, jobs: Sequence[EvalJob], data: str | None, seed0: int = 0,
                   plugins: tuple[str, ...] = ()) -> list[list[dict]]:
    """The per-episode records of each job of one batch (see ``batch_jobs``), in order. A batch whose jobs
    carry a ``retrieval_lambda`` acts with it, and the agent's own is restored after."""
    from ..tasks import get_task
    from .prompts import anchors, make_prompt
    from .rollout import records_from_returns, run_batch
    j0 = jobs[0]
    tasks = [get_task(j.task) for j in jobs]
    prompts, extras = [], []
    for job, task in zip(jobs, tasks):
        extra = {"mode": job.mode, "condition": job.label or job.mode}
        if job.mode == "offline" and job.prompt_size == 0:
            prompts.append({"observations": np.zeros((0, task.obs_dim), np.float32),
                            "actions": np.zeros((0, task.action_dim), np.float32), "rewards": np.zeros(0, np.float32)})
            extra.update(prompt_size=0, prompt_task="")
        elif job.mode == "offline":
            src = job.prompt_task or job.task
            prompts.append(make_prompt(job.prompt_source, src, job.prompt_size, data, seed0))
            extra.update(prompt_size=job.prompt_size, prompt_task=src)
        extras.append(extra)
    own = agent.retrieval_lambda
    if j0.retrieval_lambda is not None:
        agent.retrieval_lambda = float(j0.retrieval_lambda)
    try:
        returns = run_batch(agent, tasks, j0.episodes, j0.seeds, prompts if j0.mode == "offline" else None,
                            seed0=seed0, plugins=plugins)
    finally:
        agent.retrieval_lambda = own
    return [records_from_returns(task, ret, *anchors(agent.metadata[task.name], task.name), **extra)
            for task, ret, extra in zip(tasks, returns, extras)]


def run_job(agent, job: EvalJob, data: str | None, seed0: int = 0, plugins: tuple[str, ...] = ()) -> list[dict]:
    """The per-episode records of one job alone (see ``rollout.records_from_returns``)."""
    return run_batch_jobs(agent, [job], data, seed0, plugins)[0]


# ---------------------------------------------------------------------------------------- worker side
_AGENT = None
POLICIES = ("model", "retrieval")


def _init_worker(checkpoint: str, device: str, seed: int, plugins: tuple[str, ...], threads: int,
                 steps: int | None = None, policy: str = "model", acting: dict | None = None) -> None:
    """``acting``: the agent's options (``retrieval_lambda``, ``prompt_select``)."""
    global _AGENT
    import torch
    from ..inference import Agent, RetrievalAgent
    from ..tasks import load_plugins
    if threads:
        torch.set_num_threads(threads)
    load_plugins(plugins)
    cls = RetrievalAgent if policy == "retrieval" else Agent
    _AGENT = cls.load(checkpoint, device=device, seed=seed, steps=steps, **(acting or {}))


def _work(batch: list[EvalJob], out_dir: str, data: str | None, seed0: int, plugins: tuple[str, ...],
          identity: dict[str, Any]) -> str:
    for job, recs in zip(batch, run_batch_jobs(_AGENT, batch, data, seed0, plugins)):
        if not _valid(job_path(out_dir, job), identity):  # a batch cut off between two writes keeps what it wrote
            write_json_atomic(job_path(out_dir, job), {"job": asdict(job), "identity": identity, "records": recs})
    return batch[0].key


def _cost(batch: list[EvalJob]) -> float:
    """Agent steps of the batch's longest task (the batch runs as long as it) plus a share per extra task."""
    from ..tasks import get_task
    steps = [j.episodes * float(get_task(j.task).episode_length or 1000) for j in batch]
    return max(steps) * (1.0 + 0.1 * (len(batch) - 1)) * batch[0].seeds


def run_jobs(checkpoint: str | Path, jobs: Sequence[EvalJob], out_dir: str | Path, *, workers: int = 1,
             data: str | Path | None = None, device: str = "auto", seed0: int = 0, plugins: tuple[str, ...] = (),
             progress: bool = True, steps: int | None = None, batch_tasks: int = 16, shard: str | None = None,
             policy: str = "model", retrieval_lambda: float = 0.0, prompt_select: str = "auto") -> dict[str, int]:
    """Run every batch of ``jobs`` with a job lacking a result file of this identity. ``shard``: K/N, the K-th of N
    slices of the batches. ``steps``: Heun steps (None: the checkpoint's). ``policy``: ``model`` or ``retrieval``
    (``RetrievalAgent``, offline jobs with a prompt only); ``retrieval_lambda``, ``prompt_select``: the ``Agent``'s.
    Returns {"done": jobs run, "skipped": jobs already done, "batches": batches run, "identity"}."""
    from ..inference.agent import PROMPT_SELECTS
    if policy not in POLICIES:
        raise FlowDPTError(f"policy must be one of {', '.join(POLICIES)}, got {policy!r}")
    if prompt_select not in PROMPT_SELECTS:
        raise FlowDPTError(f"prompt_select must be one of {', '.join(PROMPT_SELECTS)}, got {prompt_select!r}")
    if policy == "retrieval":
        lam = retrieval_lambda or next((j.retrieval_lambda for j in jobs if j.retrieval_lambda), None)
        if lam:
            raise FlowDPTError(f"the retrieval policy plays the nearest prompt state's action alone; "
                               f"retrieval_lambda={lam:g} mixes it into the model's: use policy 'model' with it")
        bad = [j.key for j in jobs if j.mode != "offline" or j.prompt_size == 0]
        if bad:
            raise FlowDPTError(f"the retrieval policy acts from a prompt: {len(bad)} job(s) are online or have an "
                               f"empty context (e.g. {bad[0]}); run it offline with a prompt size > 0")
    acting = {"retrieval_lambda": retrieval_lambda, "prompt_select": prompt_select}
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    real_dirs(out_dir, out_dir / "jobs")
    # two evaluations into one folder would race on its result files; shards of one run side by side
    kn = parse_shard(shard)
    with exclusive(out_dir / f".shard-{kn[0]}-of-{kn[1]}" if kn else out_dir, "flowdpt eval"):
        keys = [j.key for j in jobs]
        if len(set(keys)) != len(keys):
            raise FlowDPTError("evaluation jobs must be distinct; got duplicates: "
                               f"{sorted({k for k in keys if keys.count(k) > 1})[:3]}")
        mine = take_shard(batch_jobs(jobs, batch_tasks), shard, key=lambda b: b[0].key)
        # a killed run's half-written results of these jobs: under this shard's lock no live writer has them
        remove_temps(out_dir / "jobs", {job_path(out_dir, j).name for b in mine for j in b})
        data = str(data) if data else None
        identity = run_identity(checkpoint, seed0=seed0, steps=steps, policy=policy, retrieval_lambda=retrieval_lambda,
                                prompt_select=prompt_select, device=device, batch_tasks=batch_tasks,
                                data=data_identity(data, jobs))
        found = {j.key: _read(job_path(out_dir, j)) for b in mine for j in b}  # each result file read once
        stale = [d.get("identity") or {} for d in found.values() if d is not None and d.get("identity") != identity]
        if stale:
            print(f"eval: {len(stale)} result(s) in {out_dir} were made with another "
                  f"{', '.join(_differs(stale[0], identity))}; they are rerun", flush=True)
        # counted per result file: a batch killed between two of its writes reruns whole (its jobs share one
        # batched rollout), but only its jobs without a file of this identity count as run
        need = {k for k, d in found.items() if d is None or d.get("identity") != identity}
        todo = [b for b in mine if any(j.key in need for j in b)]
        todo.sort(key=_cost, reverse=True)  # longest first, so the last batch to finish is a short one
        n_todo = len(need)
        bar = tqdm(total=n_todo, desc="eval", unit="job", disable=not progress)
        if workers <= 1 or len(todo) <= 1:
            _init_worker(str(checkpoint), device, seed0, plugins, threads=0, steps=steps, policy=policy, acting=acting)
            for b in todo:
                _work(b, str(out_dir), data, seed0, plugins, identity)
                bar.update(sum(j.key in need for j in b))
        else:
            failed = _run_pool(todo, str(checkpoint), str(out_dir), data, device, seed0, plugins, workers, bar, steps,
                               need=need, policy=policy, acting=acting, identity=identity)
            if failed:
                bar.close()
                shown = [f"{k}: {e}" for k, e in sorted(failed.items())[:3]] + (["..."] if len(failed) > 3 else [])
                raise FlowDPTError(f"{len(failed)} of {n_todo} evaluation job(s) failed ({'; '.join(shown)}); the "
                                   f"other jobs' results are kept, rerun the same command to retry the failed ones")
        bar.close()
        return {"done": n_todo, "skipped": sum(len(b) for b in mine) - n_todo, "batches": len(todo),
                "identity": identity}


def _run_pool(todo: list[list[EvalJob]], checkpoint: str, out_dir: str, data: str | None, device: str, seed0: int,
              plugins: tuple[str, ...], workers: int, bar, steps: int | None = None, restarts: int = 3, *,
              need: set[str], policy: str = "model", acting: dict | None = None, identity: dict[str, Any]
              ) -> dict[str, str]:
    """Run the batches in spawned workers; returns {job key: error} of the failed jobs. A worker that dies (a
    simulator's segfault) breaks the pool: a new one takes the unfinished batches, up to ``restarts`` times."""
    from concurrent.futures.process import BrokenProcessPool
    failed: dict[str, str] = {}
    done = lambda b: all(_valid(job_path(out_dir, j), identity) for j in b)  # noqa: E731
    # spawn, never fork: the parent may have run torch (training) and OpenMP does not survive a fork
    ctx = mp.get_context("spawn")
    for attempt in range(restarts + 1):
        left = [b for b in todo if b[0].key not in failed and not done(b)]
        if not left:
            break
        broken = False
        with ProcessPoolExecutor(min(workers, len(left)), mp_context=ctx, initializer=_init_worker,
                                 initargs=(checkpoint, device, seed0, plugins, 1, steps, policy, acting)) as pool:
            futs = {pool.submit(_work, b, out_dir, data, seed0, plugins, identity): b for b in left}
            for fut in as_completed(futs):
                batch = futs[fut]
                try:
                    fut.result()
                except BrokenProcessPool:
                    broken = True
                    continue
                except Exception as e:  # the batch's own error: report it, keep the rest going
                    for j in batch:
                        failed[j.key] = f"{type(e).__name__}: {e}"
                    names = ", ".join(j.task for j in batch[:3]) + (", ..." if len(batch) > 3 else "")
                    print(f"eval: batch of {len(batch)} job(s) ({names}) failed: {type(e).__name__}: {e}",
                          flush=True)
                bar.set_postfix_str(batch[0].task[-28:])
                bar.update(sum(j.key in need for j in batch))
        if not broken:
            break
        print(f"eval: a worker died (attempt {attempt + 1}); restarting the pool for the jobs without a result",
              flush=True)
    failed.update({j.key: "its worker process died (see the log above)" for b in todo for j in b
                   if j.key not in failed and not _valid(job_path(out_dir, j), identity)})
    return failed


def _read(path: Path) -> dict | None:
    """A result file's content, or None where it is missing, torn or not a result (the job runs again)."""
    if not path.is_file():
        return None
    try:
        d = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return d if isinstance(d, dict) and isinstance(d.get("records"), list) else None


def _valid(path: Path, identity: Mapping[str, Any] | None = None) -> bool:
    """Whether ``path`` holds a whole result, and, given an ``identity``, one made with it."""
    d = _read(path)
    return d is not None and (identity is None or d.get("identity") == dict(identity))


def load_records(out_dirs: str | Path | Iterable[str | Path], jobs: Sequence[EvalJob] | None = None,
                 identity: Mapping[str, Any] | None = None) -> list[dict]:
    """Records of finished jobs in job-key order (with ``jobs``, all of them), merging the shards in several dirs.
    Two identities never merge: with ``identity`` only its files count, without it all files read must share one."""
    dirs = [Path(out_dirs)] if isinstance(out_dirs, (str, Path)) else [Path(d) for d in out_dirs]
    files: dict[str, Path] = {}
    for d in dirs:
        for p in sorted((d / "jobs").glob("*.json")):
            if _valid(p, identity):
                files.setdefault(p.stem, p)
    if jobs is not None:
        missing = [j.key for j in jobs if j.key not in files]
        if missing:
            raise FlowDPTError(f"{len(missing)} evaluation job(s) have no result in {', '.join(map(str, dirs))}, "
                               f"e.g. {missing[0]}; rerun the evaluation (it resumes) or merge the other shards")
        files = {j.key: files[j.key] for j in jobs}
    out: list[dict] = []
    first: tuple[Path, dict] | None = None
    for k in sorted(files):
        d = _read(files[k]) or {"records": []}
        ident = d.get("identity") or {}
        if first is None:
            first = (files[k], ident)
        elif ident != first[1]:
            raise FlowDPTError(f"{files[k]} and {first[0]} were made with another "
                               f"{', '.join(_differs(ident, first[1]))}: results of two evaluations are never "
                               f"merged; evaluate into separate folders (or rerun, which redoes the stale ones)")
        out += d["records"]
    return out

