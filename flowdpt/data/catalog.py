"""What a dataset directory holds: its tasks, their metadata, files, episode index and statistics. Fields the
authors kept in their task YAMLs, not the JSON (group, split, reward_scale, episode_sparsity, scores), fall back
to flowdpt's task catalog, which ships their table."""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..atomic import cache_dir, save_npz_atomic
from ..errors import DatasetError, UnknownTaskError
from .authors import read_stats_json, stats_for
from .format import (OBS_KEY, STEP_KEY, check_file_values, check_listed_files, episode_starts, find_task_dirs,
                     history_files, metadata_path, open_h5, read_layout, read_metadata, verify_sha256)


@dataclass
class FileIndex:
    path: Path
    length: int
    ep_starts: np.ndarray  # start of every episode, global step index
    ep_stops: np.ndarray   # exclusive end of every episode

    @property
    def episodes(self) -> int:
        return len(self.ep_starts)


@dataclass
class TaskData:
    name: str
    task_dir: Path
    meta: dict[str, Any]
    group: str
    domain: str
    split: str
    obs_dim: int
    action_dim: int
    reward_scale: float
    episode_sparsity: float
    files: list[FileIndex] = field(default_factory=list)
    obs_mean: np.ndarray | None = None
    obs_std: np.ndarray | None = None

    @property
    def transitions(self) -> int:
        return sum(f.length for f in self.files)

    @property
    def episodes(self) -> int:
        return sum(f.episodes for f in self.files)


def index_file(path: Path, use_cache: bool = True, sha256: str | None = None,
               values: bool = True) -> tuple[FileIndex, int, int]:
    """(index, obs_dim, act_dim) of one history file, cached on path, size and mtime. Building it verifies the
    ``sha256`` the metadata records and every value (NaN/inf, step_num), once per change of the file: the lazy
    reader (datasets over 2 GiB) relies on that. ``values=False`` (``data check`` reads every value itself)
    skips the value check and never writes the cache."""
    if not path.is_file():
        raise DatasetError(f"{path}: not a regular file")
    st = path.stat()
    key = hashlib.sha1(f"{path.resolve()}|{st.st_size}|{st.st_mtime_ns}|v2".encode()).hexdigest()
    cfile = cache_dir() / "index" / f"{key}.npz"
    if use_cache and cfile.exists():
        try:
            z = np.load(cfile)
            return FileIndex(path, int(z["length"]), z["starts"], z["stops"]), int(z["obs_dim"]), int(z["act_dim"])
        except Exception:
            pass  # a damaged cache entry is rebuilt below
    verify_sha256(path, sha256)
    with open_h5(path) as f:
        lay = read_layout(f, str(path))
        if values:
            check_file_values(f, lay, str(path))  # what the in-RAM reader checks, for the lazy one too
        steps = np.concatenate([f[g][STEP_KEY][()] for g in lay.groups]).reshape(-1)
    if steps[0] != 0:
        raise DatasetError(f"{path}: the history must start at an episode start (step_num[0] == 0), got {steps[0]}")
    starts = episode_starts(steps)
    stops = np.append(starts[1:], len(steps))
    idx = FileIndex(path, len(steps), starts, stops)
    if use_cache and values:
        cfile.parent.mkdir(parents=True, exist_ok=True)
        save_npz_atomic(cfile, {"length": idx.length, "starts": starts, "stops": stops, "obs_dim": lay.obs_dim,
                                "act_dim": lay.action_dim})
    return idx, lay.obs_dim, lay.action_dim


def catalog_task(name: str):
    """The catalog's task of that name, or None."""
    from ..tasks import get_task
    try:
        return get_task(name)
    except UnknownTaskError:
        return None


def load_task_dir(tdir: Path, use_cache: bool = True, root_stats: dict[str, Any] | None = None,
                  root: Path | None = None, values: bool = True) -> TaskData:
    """One task directory. ``root_stats``: the dataset's stats.json (the authors' layout), used for a task
    whose own metadata has no statistics. ``values``: check every value of its files (see index_file)."""
    meta = read_metadata(tdir)
    name = meta["task_name"]
    cat = catalog_task(name)
    files = history_files(tdir)
    if not files:
        raise DatasetError(f"{tdir}: task {name!r} has metadata but no .h5 history files")
    check_listed_files(tdir, meta, files)
    listed = meta.get("files") or {}
    indexed = [index_file(p, use_cache, (listed.get(p.name) or {}).get("sha256"), values) for p in files]
    for (fi, _, _), p in zip(indexed, files):
        n = (listed.get(p.name) or {}).get("transitions")
        if n is not None and n != fi.length:
            raise DatasetError(f"{p}: holds {fi.length} transitions, the task metadata says {n}")
    dims = {(o, a) for _, o, a in indexed}
    if len(dims) > 1:
        raise DatasetError(f"{tdir}: files disagree on (obs_dim, action_dim): {sorted(dims)}")
    obs_dim, act_dim = dims.pop()
    meta_obs = (meta.get("observation_shape") or {}).get("proprio", [None])[0]
    if meta_obs is not None and meta_obs != obs_dim:
        raise DatasetError(f"{tdir}: metadata says obs_dim {meta_obs}, files hold {obs_dim}")
    if meta.get("action_dim") is not None and meta["action_dim"] != act_dim:
        raise DatasetError(f"{tdir}: metadata says action_dim {meta['action_dim']}, files hold {act_dim}")

    def pick(key, cat_attr=None, default=None):
        v = meta.get(key)
        if v is None and cat is not None:
            v = getattr(cat, cat_attr or key)
        return default if v is None else v

    group = pick("group_name", "group")
    if group is None:
        raise DatasetError(f"{tdir}: task {name!r} has no 'group_name' in its metadata and is not in the catalog")
    split = meta.get("split") or {"default": "train", "test": "test"}.get(meta.get("type")) or \
        (cat.split if cat else "train")
    td = TaskData(name=name, task_dir=tdir, meta=meta, group=group,
                  domain=meta.get("domain") or (cat.domain if cat else tdir.parent.name), split=split,
                  obs_dim=obs_dim, action_dim=act_dim, reward_scale=float(pick("reward_scale", default=1.0)),
                  episode_sparsity=float(pick("episode_sparsity", default=1.0)), files=[i for i, _, _ in indexed])
    if meta.get("obs_mean") is not None and meta.get("obs_std") is not None:
        td.obs_mean, td.obs_std = (np.asarray(meta[k], np.float64) for k in ("obs_mean", "obs_std"))
        for k, v in (("obs_mean", td.obs_mean), ("obs_std", td.obs_std)):
            if v.shape != (obs_dim,):
                raise DatasetError(f"{metadata_path(tdir)}: {k} has {v.size} entries, the files hold "
                                   f"{obs_dim}-dimensional observations")
    else:
        shipped = stats_for(root_stats, name, obs_dim, root or tdir.parent) if root_stats else None
        td.obs_mean, td.obs_std = shipped if shipped is not None else _stats_from_files(td, use_cache)
    return td


def _stats_from_files(td: TaskData, use_cache: bool) -> tuple[np.ndarray, np.ndarray]:
    """Per-task observation mean/std (ddof=1) over every row, as the authors' compute_stats; cached."""
    key = hashlib.sha1("|".join(f"{f.path.resolve()}:{f.path.stat().st_mtime_ns}" for f in td.files).encode())
    cfile = cache_dir() / "stats" / f"{key.hexdigest()}.npz"
    if use_cache and cfile.exists():
        z = np.load(cfile)
        return z["mean"], z["std"]
    n, s, ss, shift = 0, 0.0, 0.0, None
    for fi in td.files:
        with open_h5(fi.path) as f:
            for g in read_layout(f).groups:
                x = f[g][OBS_KEY][()].astype(np.float64)
                if shift is None:  # sums of squares about a shift: no cancellation when |mean| >> std
                    shift = x.mean(0)
                x = x - shift
                n, s, ss = n + len(x), s + x.sum(0), ss + (x * x).sum(0)
    mean = s / n
    std = np.sqrt(np.maximum(ss - n * mean * mean, 0.0) / max(n - 1, 1))
    mean = mean + shift
    if use_cache:
        cfile.parent.mkdir(parents=True, exist_ok=True)
        save_npz_atomic(cfile, {"mean": mean, "std": std})
    return mean, std


def scan(root: str | Path, use_cache: bool = True) -> list[TaskData]:
    """Every task under ``root``; a directory with files but no metadata is an error naming it."""
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: dataset directory does not exist")
    stats = read_stats_json(root)
    tasks = [load_task_dir(d, use_cache, stats, root) for d in find_task_dirs(root)]
    if not tasks:
        raise DatasetError(f"{root}: no task directories found (expected <task_dir>/<task_dir>.json and *.h5)")
    names = [t.name for t in tasks]
    dup = {n for n in names if names.count(n) > 1}
    if dup:
        raise DatasetError(f"{root}: task names appear in more than one directory: {sorted(dup)}")
    check_group_dims(tasks)
    return tasks


def check_group_dims(tasks: list[TaskData]) -> None:
    """Tasks of one group share its encoders and head, so their (obs_dim, action_dim) must agree."""
    first: dict[str, TaskData] = {}
    for t in tasks:
        f = first.setdefault(t.group, t)
        if (f.obs_dim, f.action_dim) != (t.obs_dim, t.action_dim):
            raise DatasetError(f"group {t.group!r} mixes (obs_dim, action_dim): {metadata_path(t.task_dir)} "
                               f"({t.name}) has ({t.obs_dim}, {t.action_dim}), {metadata_path(f.task_dir)} "
                               f"({f.name}) has ({f.obs_dim}, {f.action_dim})")


def group_stats(tasks: list[TaskData]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Observation mean/std pooled over the *training* tasks of each group (exact pooled variance)."""
    out = {}
    for g in sorted({t.group for t in tasks}):
        members = [t for t in tasks if t.group == g and t.split == "train"] or [t for t in tasks if t.group == g]
        out[g] = pooled_stats([t.transitions for t in members], [t.obs_mean for t in members],
                              [t.obs_std for t in members])
    return out


def pooled_stats(counts, means, stds) -> tuple[np.ndarray, np.ndarray]:
    """The mean and std of the union of several samples, from each one's size, mean and std (ddof 1)."""
    n = np.asarray(counts, np.float64)
    mu, sd = np.stack([np.asarray(m, np.float64) for m in means]), np.stack([np.asarray(x, np.float64) for x in stds])
    mean = (n[:, None] * mu).sum(0) / n.sum()
    var = (((n - 1)[:, None] * sd ** 2).sum(0) + (n[:, None] * (mu - mean) ** 2).sum(0)) / max(n.sum() - 1, 1)
    return mean, np.sqrt(var)


def summary(tasks: list[TaskData]) -> dict[str, Any]:
    return {"tasks": len(tasks), "groups": len({t.group for t in tasks}),
            "files": sum(len(t.files) for t in tasks), "episodes": sum(t.episodes for t in tasks),
            "transitions": sum(t.transitions for t in tasks),
            "per_task": [{"task": t.name, "group": t.group, "split": t.split, "obs_dim": t.obs_dim,
                          "action_dim": t.action_dim, "files": len(t.files), "episodes": t.episodes,
                          "transitions": t.transitions} for t in tasks]}


def metadata_for_checkpoint(tasks: list[TaskData], obs_norm: str) -> dict[str, dict[str, Any]]:
    """Per-task metadata in the authors' checkpoint layout, with the statistics the model was trained with."""
    gstats = group_stats(tasks) if obs_norm == "group" else {}
    out = {}
    for t in tasks:
        m = {k: v for k, v in t.meta.items() if k not in ("task_name", "files", "collection")}
        mean, std = gstats.get(t.group, (t.obs_mean, t.obs_std))  # gstats is empty unless obs_norm == "group"
        if obs_norm == "none":
            mean, std = np.zeros(t.obs_dim), np.ones(t.obs_dim)
        m.update({"group_name": t.group, "split": t.split, "domain": t.domain,
                  "observation_shape": {"proprio": [t.obs_dim]}, "action_dim": t.action_dim,
                  "action_type": "continuous", "reward_scale": t.reward_scale,
                  "episode_sparsity": t.episode_sparsity,
                  "obs_mean": np.asarray(mean).tolist(), "obs_std": np.asarray(std).tolist(), "obs_norm": obs_norm})
        out[t.name] = json.loads(json.dumps(m))
    return out
