"""Continuous Noise Distillation: one long history per task whose actions go from random to demonstrator:
a = clip((1 - eps) * demo(s) + eps * u), u ~ U(action box), eps decaying over the history; each step also stores
demo(s) (the DPT target). A task is done only once its metadata JSON, written last, says so."""
from __future__ import annotations

import multiprocessing as mp
import os
import sys
import time
import warnings
import zlib
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from .. import __version__
from ..atomic import real_dirs
from ..data.format import file_sha256, history_files, metadata_path, task_complete, write_history, write_json_atomic
from ..errors import FlowDPTError
from ..locks import LOCK_FILE, exclusive
from ..shards import take_shard
from ..tasks import Task, get_task, load_plugins, policy_episodes, select_tasks
from .schedules import make_schedule


@dataclass
class CollectConfig:
    episodes: int = 200            # episodes per history
    histories: int = 1             # history files per task
    schedule: str = "power"        # noise schedule name (see schedules.py)
    schedule_kwargs: dict[str, float] | None = None  # None: {"p": 1.0} for power, else the schedule's defaults
    score_episodes: int = 20       # rollouts for random_score and demonstrator_score
    seed: int = 0
    workers: int = 0               # 0: one per CPU core, at most one per task

    def __post_init__(self):
        if self.episodes < 1 or self.histories < 1:
            raise FlowDPTError(f"need at least one episode and one history per task, got episodes={self.episodes}, "
                               f"histories={self.histories}")
        if self.schedule_kwargs is None:  # only power takes p; the other schedules have other parameters
            self.schedule_kwargs = {"p": 1.0} if self.schedule == "power" else {}


def task_dir(out: str | Path, task: Task) -> Path:
    return Path(out) / task.domain / task.short_name.replace("/", "_")


def _seed(cfg: CollectConfig, task: Task, *extra: int) -> np.random.SeedSequence:
    return np.random.SeedSequence([cfg.seed, zlib.crc32(task.name.encode()), *extra])


def _episode_success(info: dict) -> float | None:
    """The episode's success flag where the suite reports one (Meta-World: solved at any step), else None."""
    s = info.get("success")
    return None if s is None else float(s)


def score_rollouts(task: Task, policy: str, episodes: int,
                   seed: np.random.SeedSequence) -> tuple[list[float], list[float | None]]:
    """Returns and success flags of ``episodes`` random or demonstrator episodes."""
    env = task.make_env(int(seed.generate_state(1)[0]))
    demo = task.make_demonstrator(env) if policy == "demonstrator" else None
    env.action_space.seed(int(seed.generate_state(2)[1]))
    act = demo if demo is not None else (lambda _obs: env.action_space.sample())
    runs = policy_episodes(env, act, episodes, int(seed.generate_state(1)[0]))
    env.close()
    return [e.ret for e in runs], [_episode_success(e.info) for e in runs]


def collect_history(task: Task, cfg: CollectConfig, index: int = 0) -> dict[str, Any]:
    """Run one CND history; return its arrays and per-episode returns."""
    ss = _seed(cfg, task, index)
    env = task.make_env(int(ss.generate_state(1)[0]))
    demo = task.make_demonstrator(env)
    space = env.action_space
    low, high = np.asarray(space.low, np.float64), np.asarray(space.high, np.float64)
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
        raise FlowDPTError(f"task {task.name!r}: CND needs a bounded action box, got low={low}, high={high}")
    rng = np.random.default_rng(ss.spawn(1)[0])
    schedule = make_schedule(cfg.schedule, **cfg.schedule_kwargs)
    rows, returns, eps_l, success_l = [], [], [], []  # rows: (observation, action, reward, step, demo action)
    for n in range(cfg.episodes):
        eps = schedule(n, cfg.episodes)
        obs, _ = env.reset(seed=int(ss.generate_state(1)[0]) + n)
        demo.reset()
        t, total, done, info = 0, 0.0, False, {}
        while not done:
            d = np.asarray(demo(obs), np.float64).reshape(low.shape)
            u = rng.uniform(low, high)
            a = np.clip((1.0 - eps) * d + eps * u, low, high)
            o = np.asarray(obs, np.float32)
            obs, r, term, trunc, info = env.step(a.astype(np.float32))
            rows.append((o, a, float(r), t, d))
            total += float(r)
            t += 1
            done = term or trunc
        returns.append(total)
        success_l.append(_episode_success(info))
        eps_l.append(eps)
    env.close()
    obs_l, act_l, rew_l, step_l, demo_l = zip(*rows)
    return {"observations": np.stack(obs_l), "actions": np.stack(act_l), "rewards": np.asarray(rew_l),
            "step_nums": np.asarray(step_l), "demonstrator_actions": np.stack(demo_l),
            "episode_returns": returns, "episode_success": success_l, "eps": eps_l}


# the settings that decide a task's histories and anchors (not ``workers``); stored under "collection"
HISTORY_SETTINGS = ("episodes", "histories", "schedule", "schedule_kwargs", "score_episodes", "seed")


def setting_changes(tdir: Path, cfg: CollectConfig) -> list[str]:
    """``setting: recorded -> asked`` for each history setting the task at ``tdir`` was collected with that
    differs from ``cfg``. A setting the metadata does not record (a converted dataset) is not compared."""
    import json
    try:
        done = json.loads(metadata_path(tdir).read_text()).get("collection") or {}
    except (OSError, ValueError, AttributeError):
        return []
    asked = json.loads(json.dumps({k: getattr(cfg, k) for k in HISTORY_SETTINGS}))
    return [f"{k}: {done[k]} -> {asked[k]}" for k in HISTORY_SETTINGS
            if isinstance(done, dict) and k in done and done[k] != asked[k]]


def refuse_other_settings(task: Task, tdir: Path, cfg: CollectConfig, others: int = 0) -> None:
    """A task collected with other settings is not the one asked for; collecting it again would discard its
    histories, so say so instead of skipping it as done or replacing it."""
    diff = setting_changes(tdir, cfg)
    if diff:
        more = f" (and {others} more task(s))" if others else ""
        raise FlowDPTError(f"{tdir}: task {task.name} was collected with other settings ({'; '.join(diff)}){more}; "
                           f"its histories are kept: collect into another --out, restore the settings, or pass "
                           f"overwrite to collect it again")


def is_complete(tdir: Path, cfg: CollectConfig | None = None) -> bool:
    """Its histories are complete (``data.format.task_complete``) and, given ``cfg``, of its history settings."""
    if not task_complete(tdir):
        return False
    try:
        return cfg is None or not setting_changes(tdir, cfg)
    except Exception:
        return False


def collect_task(task_name: str, out: str, cfg: CollectConfig, plugins: tuple[str, ...] = (),
                 overwrite: bool = False) -> dict[str, Any]:
    """Collect one task into ``out`` unless it is complete already. Returns a summary row. A task collected
    with other history settings is refused, or collected again with ``overwrite``."""
    load_plugins(plugins)
    task = get_task(task_name)
    tdir = task_dir(out, task)
    real_dirs(out, tdir)  # a linked domain or task folder would take the histories elsewhere
    if not overwrite:
        refuse_other_settings(task, tdir, cfg)
    # checked before locking too, so that skipping a complete task touches nothing; a lock file a run killed after
    # finishing the task left behind is taken and so removed
    if is_complete(tdir, cfg) and not (tdir / LOCK_FILE).exists():
        return _collect_task(task, tdir, cfg, overwrite)
    with exclusive(tdir, f"flowdpt collect {task.name}"):  # two runs on one task: the second refuses
        return _collect_task(task, tdir, cfg, overwrite)


def _collect_task(task, tdir: Path, cfg: CollectConfig, overwrite: bool = False) -> dict[str, Any]:
    if not overwrite:
        refuse_other_settings(task, tdir, cfg)  # again under the lock: another run may have finished it
    if is_complete(tdir, cfg):
        for stale in tdir.glob("*.partial"):
            stale.unlink()  # never part of a complete task; `data check` would flag it forever otherwise
        return {"task": task.name, "skipped": True}
    tdir.mkdir(parents=True, exist_ok=True)
    for stale in list(tdir.glob("*.partial")) + history_files(tdir) + [metadata_path(tdir)]:
        if stale.exists():
            stale.unlink()  # half-written or uncertified output: redo, never keep
    t0 = time.perf_counter()
    files, all_returns, obs_all, act_all, steps = {}, [], [], [], 0
    for k in range(cfg.histories):
        h = collect_history(task, cfg, k)
        name = f"history-{k:03d}.h5"
        write_history(tdir / name, h["observations"], h["actions"], h["rewards"], h["step_nums"],
                      h["demonstrator_actions"], attrs={"task_name": task.name})
        n = len(h["rewards"])
        files[name] = {"transitions": n, "sha256": file_sha256(tdir / name), "episodes": len(h["episode_returns"]),
                       "episode_returns": h["episode_returns"], "eps": h["eps"]}
        if any(x is not None for x in h["episode_success"]):  # next to the returns, where the suite has it
            files[name]["episode_success"] = h["episode_success"]
        all_returns.append(h["episode_returns"])
        obs_all.append(h["observations"])
        act_all.append(h["actions"])
        steps += n
    elapsed = time.perf_counter() - t0
    rand, rand_success = score_rollouts(task, "random", cfg.score_episodes, _seed(cfg, task, 10_001))
    demo, demo_success = score_rollouts(task, "demonstrator", cfg.score_episodes, _seed(cfg, task, 10_002))
    obs, act = np.concatenate(obs_all), np.concatenate(act_all)
    meta = task.metadata()
    meta.update({
        "random_score": float(np.mean(rand)), "demonstrator_score": float(np.mean(demo)),
        "expert_score": float(np.mean(demo)),  # the authors' name for the same anchor
        "random_score_std": float(np.std(rand)), "demonstrator_score_std": float(np.std(demo)),
        "reference_random_score": (task.reference or {}).get("random_score"),
        "reference_expert_score": (task.reference or {}).get("expert_score"),
        **{f"{who}_success": float(np.mean(s)) for who, s in (("random", rand_success), ("demonstrator", demo_success))
           if s and all(x is not None for x in s)},
        "obs_mean": obs.mean(0).tolist(), "obs_std": obs.std(0, ddof=1).tolist(),
        "acs_mean": act.mean(0).tolist(), "acs_std": act.std(0, ddof=1).tolist(),
        "transitions": steps, "files": files,
        "collection": {**asdict(cfg), "steps_per_second": steps / max(elapsed, 1e-9), "seconds": elapsed,
                       "flowdpt_version": __version__},
        "complete": True,
    })
    write_json_atomic(metadata_path(tdir), meta)
    tenth = max(1, len(all_returns[0]) // 10)
    first = float(np.mean([np.mean(r[:tenth]) for r in all_returns]))
    last = float(np.mean([np.mean(r[-tenth:]) for r in all_returns]))
    return {"task": task.name, "skipped": False, "transitions": steps, "episodes": sum(map(len, all_returns)),
            "first_tenth": first, "last_tenth": last, "random_score": meta["random_score"],
            "demonstrator_score": meta["demonstrator_score"], "steps_per_second": steps / max(elapsed, 1e-9)}


def collect(patterns: str, out: str | Path, cfg: CollectConfig | None = None, *, plugins: tuple[str, ...] = (),
            progress: bool = True, shard: str | None = None, overwrite: bool = False) -> list[dict[str, Any]]:
    """Collect every task matching ``patterns`` into ``out``, in parallel, skipping complete tasks.
    ``shard="K/N"`` keeps the K-th of N disjoint slices of the task list (one SLURM array job each).
    A task collected with other history settings is refused before any work (``overwrite``: collected again)."""
    cfg = cfg or CollectConfig()
    load_plugins(plugins)
    tasks = select_tasks(patterns)
    named = {p.strip() for p in patterns.split(",")}
    # A task no install can run (Pusher-v4 needs mujoco < 3) is skipped by a glob, with a warning; naming it
    # runs it, which raises its own error.
    unavailable = [t for t in tasks if t.params.get("unavailable") and not named & {t.name, t.short_name}]
    for t in unavailable:
        warnings.warn(f"collect: skipping {t.name}: {t.params['unavailable']}", stacklevel=2)
    tasks = take_shard([t for t in tasks if t not in unavailable], shard, key=lambda t: t.name)
    for t in tasks:
        if not t.runnable:
            t.make_env()  # raises the clear missing-suite error
    other = [t for t in tasks if not overwrite and setting_changes(task_dir(out, t), cfg)]
    if other:
        refuse_other_settings(other[0], task_dir(out, other[0]), cfg, others=len(other) - 1)
    workers = cfg.workers or min(os.cpu_count() or 1, len(tasks))
    rows: list[dict[str, Any]] = []
    bar = tqdm(total=len(tasks), desc="collect", unit="task", disable=not progress)
    if workers <= 1:
        for t in tasks:
            rows.append(collect_task(t.name, str(out), cfg, plugins, overwrite))
            bar.update()
    else:
        # fork is cheap, but not after JAX has started its threads in this process (Kinetix): a forked child
        # can deadlock on a lock one of them held, as JAX warns
        fork = "fork" in mp.get_all_start_methods() and "jax" not in sys.modules
        ctx = mp.get_context("fork" if fork else "spawn")
        with ProcessPoolExecutor(workers, mp_context=ctx) as pool:
            futs = [pool.submit(collect_task, t.name, str(out), cfg, plugins, overwrite) for t in tasks]
            for fut in as_completed(futs):
                rows.append(fut.result())
                bar.update()
    bar.close()
    return sorted(rows, key=lambda r: r["task"])
