"""The DPT sampler: (query, context, target) samples from learning histories, batched by task group. As the
authors' loader: from a random step t0 of one history, the rest of that episode, then later episodes
Geometric(1/episode_sparsity) apart (then random unpicked ones if the file runs out), until L+1 transitions.
The last one is the query (its observation; its demonstrator action is the target); the other L, jointly
permuted, are the context, which never holds the query's own action and reward."""
from __future__ import annotations

import fnmatch
import os
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping, Sequence

import h5py
import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from ..errors import ConfigError, DatasetError
from .catalog import FileIndex, TaskData, group_stats, scan
from .format import ACT_KEY, OBS_KEY, REW_KEY, read_history, read_layout

PRELOAD_LIMIT_BYTES = 2 << 30  # keep whole datasets in RAM up to this size; read lazily from HDF5 above it


def select(tasks: list[TaskData], patterns: str | Sequence[str] | None, split: str | None) -> list[TaskData]:
    if isinstance(patterns, str):
        patterns = [p.strip() for p in patterns.split(",") if p.strip()]
    out = [t for t in tasks if (split in (None, "all") or t.split == split)
           and (not patterns or any(fnmatch.fnmatchcase(t.name, p) for p in patterns))]
    for p in patterns or ():
        if not any(fnmatch.fnmatchcase(t.name, p) for t in tasks):
            raise DatasetError(f"task pattern {p!r} matches no task in the dataset "
                               f"(it has {', '.join(t.name for t in tasks[:5])}{', ...' if len(tasks) > 5 else ''})")
    if not out:
        raise DatasetError(f"no task left after selecting patterns={patterns} split={split}")
    return out


def _share(name: str, value: float, of: str) -> float:
    if not 0.0 <= value <= 1.0:
        raise ConfigError(f"{name} is a share of {of} in [0, 1], got {value}")
    return float(value)


def range_steps(ranges: np.ndarray) -> np.ndarray:
    """The steps of [start, stop) ranges, in order."""
    return np.concatenate([np.arange(a, b) for a, b in ranges])


class _FileReader:
    """Reads index ranges of one history: from RAM when preloaded, else from HDF5 opened in *this* process
    (h5py handles must not cross a fork, so each DataLoader worker opens its own)."""

    def __init__(self, fi: FileIndex, preload: bool):
        self.fi = fi
        self.arrays: dict[str, np.ndarray] | None = None
        self._pid, self._file, self._layout = None, None, None
        if preload:
            h = read_history(fi.path)
            self.arrays = {OBS_KEY: h["observation"], ACT_KEY: h["action"], REW_KEY: h["reward"],
                           "demo": h["demonstrator_action"]}

    def __getstate__(self):
        return {**self.__dict__, "_pid": None, "_file": None, "_layout": None}

    def _open(self):
        if self._pid != os.getpid():
            self._file = h5py.File(self.fi.path, "r")
            self._layout = read_layout(self._file, str(self.fi.path))
            self._pid = os.getpid()
        return self._file, self._layout

    def read(self, key: str, ranges: np.ndarray) -> np.ndarray:
        """Rows of ``key`` for [start, stop) ranges (sorted, non-overlapping), concatenated."""
        if self.arrays is not None:
            return self.arrays[key][range_steps(ranges)]
        f, lay = self._open()
        dkey = lay.demo_key if key == "demo" else key
        parts = []
        for a, b in ranges:
            g0 = int(np.searchsorted(lay.stops, a, side="right"))
            while a < b:
                s, hi = int(lay.starts[g0]), min(b, int(lay.stops[g0]))
                parts.append(f[lay.groups[g0]][dkey][a - s:hi - s])
                a, g0 = hi, g0 + 1
        return np.concatenate(parts)


def gather_window(fi: FileIndex, t0: int, need: int, sparsity: float, rng: np.random.Generator) -> np.ndarray:
    """[start, stop) ranges, chronological and merged, holding exactly ``need`` transitions from ``fi``."""
    e0 = int(np.searchsorted(fi.ep_starts, t0, side="right") - 1)
    pieces = [(t0, int(fi.ep_stops[e0]))]
    have = pieces[0][1] - pieces[0][0]
    picked = np.zeros(fi.episodes, bool)
    picked[e0] = True
    if have < need and e0 + 1 < fi.episodes:
        # Geometric gaps (mean = episode_sparsity), drawn in one go: enough for the worst case of 1-step episodes.
        lens = fi.ep_stops - fi.ep_starts
        k = min(fi.episodes - e0 - 1, need)
        eps = e0 + np.cumsum(rng.geometric(1.0 / max(sparsity, 1.0), size=k))
        eps = eps[eps < fi.episodes]
        eps = eps[:int(np.searchsorted(np.cumsum(lens[eps]), need - have, side="left")) + 1]  # enough to fill it
        picked[eps] = True
        have += int(lens[eps].sum())
        pieces += [(int(fi.ep_starts[e]), int(fi.ep_stops[e])) for e in eps]
    if have < need:
        # The file ran out: top up with random unpicked episodes, later ones first (as the authors do).
        rest = np.flatnonzero(~picked)
        later, earlier = rest[rest > e0], rest[rest < e0]
        for e in np.concatenate([rng.permutation(later), rng.permutation(earlier)]):
            pieces.append((int(fi.ep_starts[e]), int(fi.ep_stops[e])))
            have += int(fi.ep_stops[e] - fi.ep_starts[e])
            if have >= need:
                break
    if have < need:
        raise DatasetError(f"{fi.path}: only {have} transitions, a window needs {need}")
    r = np.array(sorted(pieces), np.int64)
    # truncate the chronologically last piece so exactly `need` transitions remain
    total = np.cumsum(r[:, 1] - r[:, 0])
    last = int(np.searchsorted(total, need))
    r = r[:last + 1]
    r[-1, 1] -= int(total[last] - need)
    # merge touching ranges: each run of them becomes one, from its first start to its last stop
    head = np.r_[True, r[1:, 0] != r[:-1, 1]]
    return np.stack([r[head, 0], r[np.r_[head[1:], True], 1]], axis=1)


class DPTDataset(Dataset):
    """DPT samples from a dataset directory; item ``i`` of epoch ``e`` depends only on (seed, e, i), so runs
    reproduce with any number of workers or ranks. ``weights``: ``"volume"`` (by transitions, as the authors),
    ``"task"``, ``"domain"`` (uniform over domains, each scaled by ``domain_share``, then tasks) or task-name
    globs to weights. ``obs_norm``: ``"task"`` (the authors'), ``"group"`` (pooled over the group's training
    tasks: fits unseen tasks, leaks no task identity) or ``"none"``. Query shares: ``independent_query``, a random
    transition of the history (Lee et al. 2023), which like an offline prompt's cannot be answered by copying a
    neighbour; ``context_query``, one of the context's, labelled with the demonstrator's action there, the
    retrieval a held-out task's prompt asks for (REGENT, Sridhar et al. 2024); the rest, the window's last.
    ``late_windows``: the share of windows in the last ``late_fraction`` of their history (CND noise near 0),
    like evaluation's demonstrator prompts. ``nearest_windows``: the share of samples whose context is the
    ``context_len`` transitions nearest a random query in a span of ``nearest_span`` windows (other episodes'
    first, nearest first, unshuffled), as ``Agent(prompt_select="nearest")`` shows it; ``nearest_domains``
    limits it to domains whose states name the task (Meta-World's goals, not MuJoCo's physics). ``queries``:
    query copies per sample (cached layout), each drawn anew; a retrieved context's are all its one query.
    ``augment``: the share of samples seen through ``augmented``'s random transform, drawn from the sample's
    own generator (task augmentation, GPICL, Kirsch et al. 2022): the query alone then no longer names the
    policy, so only reading the context pays. Training only; ``augment_domains`` as ``nearest_domains``.
    """

    def __init__(self, root: str | Path, context_len: int = 256, tasks: str | Sequence[str] | None = None, *,
                 split: str | None = "train", weights: str | Mapping[str, float] = "volume",
                 obs_norm: str = "task", samples_per_epoch: int | None = None, seed: int = 0,
                 preload: bool | None = None, use_cache: bool = True, permute: bool = True,
                 domain_share: Mapping[str, float] | None = None, independent_query: float = 0.0,
                 queries: int = 1, late_windows: float = 0.0, late_fraction: float = 0.1,
                 context_query: float = 0.0, nearest_windows: float = 0.0, nearest_span: int = 4,
                 nearest_domains: Sequence[str] | None = None, augment: float = 0.0,
                 augment_domains: Sequence[str] | None = None):
        if context_len < 1:
            raise ConfigError(f"context_len must be >= 1, got {context_len}")
        self.independent_query = _share("independent_query", independent_query, "samples")
        if not 0.0 <= context_query <= 1.0 - independent_query:
            raise ConfigError(f"context_query is a share of queries in [0, 1 - independent_query] = "
                              f"[0, {1.0 - independent_query:g}], got {context_query}")
        self.context_query = float(context_query)
        self.late_windows = _share("late_windows", late_windows, "windows")
        if not 0.0 < late_fraction <= 1.0:
            raise ConfigError(f"late_fraction is a share of the history in (0, 1], got {late_fraction}")
        self.late_fraction = float(late_fraction)
        self.nearest_windows = _share("nearest_windows", nearest_windows, "samples")
        if int(nearest_span) < 1:
            raise ConfigError(f"nearest_span is a span in windows of context_len, >= 1, got {nearest_span}")
        self.nearest_span = int(nearest_span)
        if int(queries) < 1:
            raise ConfigError(f"queries must be >= 1, got {queries}")
        self.queries = int(queries)
        if obs_norm not in ("task", "group", "none"):
            raise ConfigError(f"obs_norm must be 'task', 'group' or 'none', got {obs_norm!r}")
        self.root, self.context_len, self.seed, self.permute = Path(root), int(context_len), int(seed), permute
        self.obs_norm = obs_norm
        self.all_tasks = scan(self.root, use_cache)
        self.tasks = select(self.all_tasks, tasks, split)
        gstats = group_stats(self.all_tasks)  # before dropping short files: pool over every row, as the stats
        need = self.context_len + 1
        for t in self.tasks:
            t.files = [f for f in t.files if f.length >= need]
            if not t.files:
                raise DatasetError(f"task {t.name!r}: no history file has the {need} transitions a window of "
                                   f"context_len={self.context_len} needs; lower context_len or collect more")
        self.groups = sorted({t.group for t in self.tasks})
        stats = {t.name: {"task": (t.obs_mean, t.obs_std), "group": gstats[t.group],
                          "none": (np.zeros(t.obs_dim), np.ones(t.obs_dim))}[obs_norm] for t in self.tasks}
        self.norm = {n: (np.asarray(m, np.float32), (np.asarray(sd) + 1e-6).astype(np.float32))
                     for n, (m, sd) in stats.items()}
        self.weights = self._weights(weights, domain_share)
        where = split or "selected"
        self.nearest_task = self._domain_mask("nearest_domains", nearest_domains, "nearest_windows",
                                              nearest_windows, "with a retrieved context", where)
        self.augment = _share("augment", augment, "samples")
        self.augment_task = self._domain_mask("augment_domains", augment_domains, "augment", augment,
                                              "that are transformed", where)
        total_bytes = sum(f.path.stat().st_size for t in self.tasks for f in t.files)
        preload = total_bytes <= PRELOAD_LIMIT_BYTES if preload is None else preload
        self.readers = [[_FileReader(f, preload) for f in t.files] for t in self.tasks]
        self.file_p = [np.array([f.length for f in t.files], np.float64) / sum(f.length for f in t.files)
                       for t in self.tasks]
        vol = sum(t.transitions for t in self.tasks)
        self.samples_per_epoch = int(samples_per_epoch or max(1, vol // self.context_len))
        self.set_epoch(0)

    def _domain_mask(self, name: str, domains: Sequence[str] | None, share_name: str, share: float, what: str,
                     where: str) -> list[bool]:
        """Per task, whether ``share`` applies to it: ``domains`` (None: all) must name selected domains."""
        if domains is not None and not share:
            raise ConfigError(f"{name}={list(domains)} needs {share_name} > 0 (the share of those domains' samples "
                              f"{what}), got {share}")
        doms = sorted({t.domain for t in self.tasks})
        unknown = sorted(set(domains or ()) - set(doms))
        if unknown:
            raise ConfigError(f"{name} names domains with no {where} task: {unknown}; the domains are {doms}")
        return [domains is None or t.domain in domains for t in self.tasks]

    def _weights(self, weights, domain_share=None) -> np.ndarray:
        if domain_share and weights != "domain":
            raise ConfigError(f"domain_share needs weights='domain', got weights={weights!r}")
        if isinstance(weights, Mapping):
            w = np.array([sum(v for k, v in weights.items() if fnmatch.fnmatchcase(t.name, k)) for t in self.tasks])
        elif weights == "volume":
            w = np.array([t.transitions for t in self.tasks], np.float64)
        elif weights == "task":
            w = np.ones(len(self.tasks))
        elif weights == "domain":
            doms = [t.domain for t in self.tasks]
            share = dict(domain_share or {})
            unknown = sorted(set(share) - set(doms))
            if unknown:
                raise ConfigError(f"domain_share names domains with no training task: {unknown}; "
                                 f"the domains are {sorted(set(doms))}")
            w = np.array([float(share.get(d, 1.0)) / doms.count(d) for d in doms])
        else:
            raise ConfigError(f"weights must be 'volume', 'task', 'domain' or a mapping, got {weights!r}")
        if w.sum() <= 0:
            raise ConfigError("task weights sum to zero")
        return w / w.sum()

    # ------------------------------------------------------------------ epoch plan: which task fills each slot
    def set_epoch(self, epoch: int) -> None:
        self.epoch, self._plan = int(epoch), None

    @property
    def plan(self) -> np.ndarray:
        if self._plan is None:
            rng = np.random.default_rng([self.seed, self.epoch, 0xD9])
            self._plan = rng.choice(len(self.tasks), size=self.samples_per_epoch, p=self.weights)
        return self._plan

    def group_of(self, i: int) -> str:
        return self.tasks[int(self.plan[i])].group

    def __len__(self) -> int:
        return self.samples_per_epoch

    def __getitem__(self, i: int) -> dict[str, Any]:
        return self.sample(int(self.plan[i]), np.random.default_rng([self.seed, self.epoch, int(i), 0x5A]))

    def window(self, ti: int, rng: np.random.Generator, need: int | None = None
               ) -> tuple[TaskData, FileIndex, _FileReader, np.ndarray]:
        """A window of ``need`` (default ``context_len + 1``; at most the file) transitions of task index
        ``ti``: (task, file, its reader, the window's chronological [start, stop) ranges)."""
        t = self.tasks[ti]
        fi_idx = int(rng.choice(len(t.files), p=self.file_p[ti]))
        fi, reader = t.files[fi_idx], self.readers[ti][fi_idx]
        need = min(need or self.context_len + 1, fi.length)
        hi = min(max(1, fi.length - int(np.ceil(need * max(t.episode_sparsity, 1.0)))), fi.length - need + 1)
        lo = 0
        if self.late_windows and rng.random() < self.late_windows:  # no draw at 0: the default stays draw for draw
            lo = min(hi - 1, int((1.0 - self.late_fraction) * fi.length))
        return t, fi, reader, gather_window(fi, int(rng.integers(lo, hi)), need, t.episode_sparsity, rng)

    def sample(self, ti: int, rng: np.random.Generator) -> dict[str, Any]:
        """One sample of task index ``ti``."""
        # no draw at 0 or outside nearest_domains, so the default draws stay the same
        if self.nearest_windows and self.nearest_task[ti] and rng.random() < self.nearest_windows:
            out = self._nearest_sample(ti, rng)
        else:
            out = self.window_sample(ti, rng)
        # drawn last, so an augmented sample is the same sample seen through a transform; no draw at 0
        if self.augment and self.augment_task[ti] and rng.random() < self.augment:
            out = augmented(out, rng)
        return out

    def window_sample(self, ti: int, rng: np.random.Generator) -> dict[str, Any]:
        """A sample whose context is a window of the history (see the class docstring)."""
        t, fi, reader, ranges = self.window(ti, rng)
        obs, act = reader.read(OBS_KEY, ranges), reader.read(ACT_KEY, ranges)
        rew = reader.read(REW_KEY, ranges).reshape(-1)
        q = last = int(ranges[-1, 1]) - 1  # the query: last gathered transition
        query = obs[-1]
        iq, cq = self.independent_query, self.context_query
        if self.queries == 1:
            u = rng.random() if iq or cq else 1.0  # no draw when both are 0: the default stays draw for draw
            if u < iq:
                q = self._outside(ranges, fi.length, rng, default=q)
            elif u < iq + cq:
                q = self._inside(ranges, rng, 1)[0]
            if q != last:
                query = reader.read(OBS_KEY, np.array([[q, q + 1]]))[0]
            target = reader.read("demo", np.array([[q, q + 1]]))[0]
        else:
            u = rng.random(self.queries)
            qs = np.array([self._outside(ranges, fi.length, rng, default=q) if d else q for d in u < iq])
            if cq:
                inside = (u >= iq) & (u < iq + cq)
                qs[inside] = self._inside(ranges, rng, int(inside.sum()))
            rows = np.stack([qs, qs + 1], axis=1)
            query, target = reader.read(OBS_KEY, rows), reader.read("demo", rows)
        mean, std = self.norm[t.name]
        obs, query = (obs - mean) / std, (query - mean) / std
        perm = rng.permutation(self.context_len) if self.permute else np.arange(self.context_len)
        return _sample(t, query, target, obs[:-1][perm], act[:-1][perm], rew[:-1][perm])

    def _nearest_sample(self, ti: int, rng: np.random.Generator) -> dict[str, Any]:
        """A sample with a retrieved context (see ``nearest_windows``)."""
        L = self.context_len
        t, fi, reader, ranges = self.window(ti, rng, need=self.nearest_span * L + 1)
        steps = range_steps(ranges)
        mean, std = self.norm[t.name]
        obs = (reader.read(OBS_KEY, ranges) - mean) / std
        k = int(rng.integers(0, len(steps)))
        episode = np.searchsorted(fi.ep_starts, steps, side="right")
        d = ((obs - obs[k]) ** 2).sum(1)
        order = np.lexsort((d, episode == episode[k]))  # other episodes first, then by distance
        near = order[order != k][:L]  # the query itself is not its own neighbour
        act, rew = reader.read(ACT_KEY, ranges)[near], reader.read(REW_KEY, ranges).reshape(-1)[near]
        target = reader.read("demo", np.array([[steps[k], steps[k] + 1]]))[0]
        query = obs[k]
        if self.queries > 1:
            query, target = np.repeat(query[None], self.queries, 0), np.repeat(target[None], self.queries, 0)
        return _sample(t, query, target, obs[near], act, rew)

    @staticmethod
    def _inside(ranges: np.ndarray, rng: np.random.Generator, n: int) -> np.ndarray:
        """``n`` uniformly random steps of the window's context: its transitions but the last (the query's)."""
        steps = range_steps(ranges)[:-1]
        return steps[rng.integers(0, len(steps), size=n)]

    @staticmethod
    def _outside(ranges: np.ndarray, length: int, rng: np.random.Generator, default: int) -> int:
        """A uniformly random step of the file outside the window's ranges (``default`` if the window is all)."""
        free = length - int((ranges[:, 1] - ranges[:, 0]).sum())
        if free <= 0:
            return default
        k = int(rng.integers(0, free))
        for a, b in ranges:  # ranges are sorted: shift k past every range at or before it
            if k >= a:
                k += b - a
        return k


def _sample(t: TaskData, query: np.ndarray, target: np.ndarray, obs: np.ndarray, act: np.ndarray,
            rew: np.ndarray) -> dict[str, Any]:
    """A DPT sample of task ``t`` from its query, its target and its context's rows (rewards unscaled)."""
    return {"task": t.name, "group": t.group,
            "query_observation": query.astype(np.float32), "target_action": target.astype(np.float32),
            "context_observations": obs.astype(np.float32), "context_actions": act.astype(np.float32),
            "context_rewards": (rew * t.reward_scale).astype(np.float32)}


def random_orthogonal(dim: int, rng: np.random.Generator) -> np.ndarray:
    """A Haar-random ``dim`` x ``dim`` orthogonal matrix (QR of a Gaussian, signs fixed by R's diagonal)."""
    q, r = np.linalg.qr(rng.standard_normal((dim, dim)))
    return q * np.where(np.diag(r) < 0, -1.0, 1.0)


def augmented(sample: dict[str, Any], rng: np.random.Generator) -> dict[str, Any]:
    """``sample`` seen through one random transform: observations (rows of the last axis) times a Haar-random
    orthogonal matrix, actions through a random signed permutation of their dimensions (keeping a box like
    [-1, 1]). Rewards stay: the transform renames the task, it does not change how well the history did."""
    obs_dim, act_dim = sample["context_observations"].shape[-1], sample["context_actions"].shape[-1]
    q = random_orthogonal(obs_dim, rng)
    perm, sign = rng.permutation(act_dim), rng.choice(np.array([-1.0, 1.0]), size=act_dim)
    obs = lambda x: (x.astype(np.float64) @ q.T).astype(np.float32)  # noqa: E731
    act = lambda x: (x[..., perm] * sign).astype(np.float32)  # noqa: E731
    return {**sample, "query_observation": obs(sample["query_observation"]),
            "context_observations": obs(sample["context_observations"]),
            "target_action": act(sample["target_action"]), "context_actions": act(sample["context_actions"])}


# ---------------------------------------------------------------------------------------------- batching
class GroupRows:
    """A batch dataclass of one task group: ``group``, ``tasks``, then one tensor per field."""

    def to(self, device, non_blocking: bool = False):
        return replace(self, **{f.name: getattr(self, f.name).to(device, non_blocking=non_blocking)
                                for f in fields(self)[2:]})

    def __len__(self) -> int:
        return len(self.tasks)


@dataclass
class GroupBatch(GroupRows):
    """All rows of one task group in a batch, stacked so the group's encoders and head run once."""
    group: str
    tasks: list[str]
    query_observation: torch.Tensor     # (B, obs_dim), or (B, queries, obs_dim) with several query copies
    context_observations: torch.Tensor  # (B, L, obs_dim)
    context_actions: torch.Tensor       # (B, L, act_dim)
    context_rewards: torch.Tensor       # (B, L)
    target_action: torch.Tensor         # (B, act_dim), or (B, queries, act_dim)


def stack_by_group(items: list[dict[str, Any]], keys: Sequence[str]) -> list[tuple[str, list[str], list[torch.Tensor]]]:
    """(group, tasks, one stacked tensor per key) per group: groups sorted, items in arrival order in a group."""
    by: dict[str, list[dict[str, Any]]] = {}
    for it in items:
        by.setdefault(it["group"], []).append(it)
    return [(g, [r["task"] for r in rows], [torch.from_numpy(np.stack([r[k] for r in rows])) for k in keys])
            for g, rows in sorted(by.items())]


def collate_groups(items: list[dict[str, Any]]) -> list[GroupBatch]:
    """Stack items per group (see ``stack_by_group``)."""
    keys = ("query_observation", "context_observations", "context_actions", "context_rewards", "target_action")
    return [GroupBatch(g, tasks, *ts) for g, tasks, ts in stack_by_group(items, keys)]


class DPTBatchSampler(Sampler[list[int]]):
    """Epoch slots split across ranks (rank r takes every world-th slot), shuffled, cut into batches whose
    rows are sorted by group. ``set_epoch`` also advances the dataset's plan."""

    def __init__(self, dataset: DPTDataset, batch_size: int, *, rank: int = 0, world_size: int = 1,
                 drop_last: bool = True):
        self.ds, self.batch_size, self.rank, self.world = dataset, int(batch_size), int(rank), int(world_size)
        self.drop_last = drop_last
        self.skip = 0  # batches to skip at the start of the next iteration (exact resume), without loading them

    def set_epoch(self, epoch: int) -> None:
        self.ds.set_epoch(epoch)

    def __len__(self) -> int:
        if self.drop_last:  # the same batch count on every rank, or DDP ranks wait on each other forever
            return (len(self.ds) // self.world) // self.batch_size
        n = len(range(self.rank, len(self.ds), self.world))
        return -(-n // self.batch_size)

    def __iter__(self) -> Iterator[list[int]]:
        rng = np.random.default_rng([self.ds.seed, self.ds.epoch, self.rank, 0xB5])
        slots = rng.permutation(np.arange(self.rank, len(self.ds), self.world))
        plan = self.ds.plan
        skip, self.skip = self.skip, 0
        for b in range(skip, len(self)):
            idx = slots[b * self.batch_size:(b + 1) * self.batch_size]
            gid = np.array([self.ds.groups.index(self.ds.tasks[int(plan[i])].group) for i in idx])
            yield [int(i) for i in idx[np.argsort(gid, kind="stable")]]


def iterate_batches(dataset: DPTDataset, batch_size: int, epoch: int = 0, **kw) -> Iterable[list[GroupBatch]]:
    """Single-process convenience: batches of one epoch, without a DataLoader."""
    bs = DPTBatchSampler(dataset, batch_size, **kw)
    bs.set_epoch(epoch)
    for idx in bs:
        yield collate_groups([dataset[i] for i in idx])
