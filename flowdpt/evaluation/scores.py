"""Normalised scores (paper section 4) aggregated with the interquartile mean (IQM): it ignores the few tasks that
fail or explode yet uses half the data, so it moves less between seeds than the median. Its bootstrap CI resamples
runs within each task only: resampling tasks would mix task difficulty into a CI meant to show how much the seeds
matter. Plain numpy / scipy, so ``flowdpt eval`` loads it without torch."""
from __future__ import annotations

import math
from dataclasses import dataclass
from numbers import Real
from typing import Any, Iterable, Mapping, Sequence

import numpy as np
from scipy import stats

from ..errors import FlowDPTError

__all__ = ["ScoreError", "IQMResult", "TaskSummary", "Aggregate", "normalize", "iqm", "iqm_ci", "run_matrix",
           "aggregate", "iqm_episode_range", "group_records"]

# Fraction cut from each end for the IQM: 25 % low + 25 % high leaves the interquartile half.
_IQM_CUT = 0.25

# The bootstrap draws replicates in blocks of at most this many resampled entries, so 2000 replicates of a large
# evaluation do not need gigabytes. Blocks cannot change the numbers: Generator.random takes one 64-bit word per
# double, so k blocks give the same stream as one big draw (tests pin this).
_MAX_BLOCK_ENTRIES = 1 << 22


class ScoreError(FlowDPTError, ValueError):
    """Bad input to scoring: the message names the offending value; still a ValueError for callers."""


@dataclass(frozen=True)
class IQMResult:
    """IQM of normalised scores with its bootstrap percentile CI [low, high]; ``n_runs`` (rows, e.g. seeds) and
    ``n_tasks`` (columns) count those with at least one score, to show how much data is behind a number."""

    iqm: float
    low: float
    high: float
    n_runs: int
    n_tasks: int

    def to_dict(self) -> dict[str, float | int]:
        """Plain Python floats/ints, so ``json.dumps(..., allow_nan=False)`` works on it."""
        return {"iqm": float(self.iqm), "low": float(self.low), "high": float(self.high),
                "n_runs": int(self.n_runs), "n_tasks": int(self.n_tasks)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "IQMResult":
        """Inverse of :meth:`to_dict`, so plots can be redrawn from a results.json."""
        return cls(iqm=float(d["iqm"]), low=float(d["low"]), high=float(d["high"]),
                   n_runs=int(d["n_runs"]), n_tasks=int(d["n_tasks"]))


def _json_float(v: float) -> float | None:
    """NaN (no data) becomes None: strict JSON has no NaN."""
    v = float(v)
    return None if math.isnan(v) else v


def _check_anchor(name: str, value: Any) -> np.ndarray:
    if value is None:
        raise ScoreError(f"{name} is None: normalisation needs both a random_score and a demonstrator_score")
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ScoreError(f"{name}={value!r} is not a number") from exc
    if not np.all(np.isfinite(arr)):
        raise ScoreError(f"{name}={value!r} is not finite: normalisation needs finite random_score and "
                         f"demonstrator_score")
    return arr


def normalize(raw: float | np.ndarray | Sequence[float], random_score: float | np.ndarray,
              demonstrator_score: float | np.ndarray) -> float | np.ndarray:
    """``(raw - random) / (demonstrator - random)``: 0 is the random policy, 1 the demonstrator; a float for a
    scalar, else an array (the anchors broadcast). A NaN in ``raw`` stays NaN (a missing episode); bad anchors
    raise :class:`ScoreError`, because an infinite or NaN score would corrupt every aggregate."""
    r = _check_anchor("random_score", random_score)
    d = _check_anchor("demonstrator_score", demonstrator_score)
    span = d - r
    if np.any(span == 0):
        raise ScoreError(f"demonstrator_score ({demonstrator_score!r}) equals random_score ({random_score!r}): "
                         f"the normalised score is undefined for this task")
    try:
        x = np.asarray(raw, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ScoreError(f"raw score {raw!r} is not a number") from exc
    out = (x - r) / span
    return float(out) if np.ndim(out) == 0 else out


def iqm(x: float | np.ndarray | Sequence[float]) -> float:
    """Interquartile mean of all entries (flattened), ``scipy.stats.trim_mean(x, 0.25)``: for n = 8, entries 3..6
    of the sorted data. NaN entries are missing and ignored, so ``iqm(m) == iqm_ci(m).iqm`` with missing runs."""
    a = np.asarray(x, dtype=float).ravel()
    a = a[~np.isnan(a)]
    if a.size == 0:
        raise ScoreError("iqm of an empty array (or all NaN): there are no scores to aggregate")
    return float(stats.trim_mean(a, _IQM_CUT))


def _stratified_entries(scores: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, int]:
    """Valid entries laid out task by task, plus for every entry its task's first index and run count."""
    valid = ~np.isnan(scores)
    counts = valid.sum(axis=0)                                   # runs per task
    keep = counts > 0                                            # a task with no score at all is absent
    if not np.any(keep):
        raise ScoreError("iqm_ci: every entry is NaN, there are no scores to aggregate")
    # Column-major order puts each task's runs next to each other: values[offset_j : offset_j + n_j].
    values = scores.T[valid.T]
    counts = counts[keep]
    offsets = np.concatenate(([0], np.cumsum(counts)[:-1]))
    entry_offset = np.repeat(offsets, counts)
    entry_count = np.repeat(counts, counts)
    n_runs = int(np.count_nonzero(valid.any(axis=1)))
    return values, entry_offset, entry_count, n_runs, int(keep.sum())


def iqm_ci(scores: np.ndarray | Sequence[Sequence[float]], *, n_boot: int = 2000, ci: float = 0.95,
           seed: int = 0) -> IQMResult:
    """IQM of a runs x tasks matrix with a stratified-bootstrap percentile CI. ``scores[i, j]`` is run i (e.g.
    seed) on task j; NaN marks a missing run, so tasks may have different run counts. Each replicate resamples
    every task's own runs (as many, with replacement) and takes the IQM over all entries; ``[low, high]`` are the
    ``(1 -+ ci) / 2`` percentiles, bit for bit the same for one ``seed``. With one run per task the CI has zero
    width: there is no seed-to-seed spread to measure."""
    m = np.asarray(scores, dtype=float)
    if m.ndim != 2:
        raise ScoreError(f"iqm_ci expects a 2-D runs x tasks array, got shape {m.shape}")
    if np.any(np.isinf(m)):
        raise ScoreError("iqm_ci: scores contain inf; NaN marks a missing run, inf is a bad score "
                         "(check the normalisation anchors)")
    if isinstance(n_boot, bool) or not isinstance(n_boot, (int, np.integer)) or n_boot < 1:
        raise ScoreError(f"n_boot must be a positive integer, got {n_boot!r}")
    if not (isinstance(ci, Real) and 0.0 < ci < 1.0):
        raise ScoreError(f"ci must be a confidence level strictly between 0 and 1, got {ci!r}")

    values, entry_offset, entry_count, n_runs, n_tasks = _stratified_entries(m)
    point = float(stats.trim_mean(values, _IQM_CUT))

    # Not scipy.stats.bootstrap: it refuses samples of fewer than two observations (`--seeds 1`, or a task with
    # one surviving run). One uniform per (replicate, entry) maps into the entry's own task,
    # index = offset_j + floor(u * n_j), so every task keeps its runs and its run count.
    rng = np.random.default_rng(seed)
    n_entries = values.size
    block = max(1, _MAX_BLOCK_ENTRIES // n_entries)
    boot = np.empty(n_boot, dtype=float)
    for start in range(0, n_boot, block):                        # blocks of replicates, bounded memory
        stop = min(n_boot, start + block)
        u = rng.random((stop - start, n_entries))
        local = np.minimum((u * entry_count).astype(np.int64), entry_count - 1)  # guard u*n rounding to n
        boot[start:stop] = stats.trim_mean(values[entry_offset + local], _IQM_CUT, axis=1)

    alpha = (1.0 - ci) / 2.0
    low, high = np.quantile(boot, [alpha, 1.0 - alpha])
    return IQMResult(iqm=point, low=float(low), high=float(high), n_runs=n_runs, n_tasks=n_tasks)


def _record_value(rec: Mapping[str, Any], name: str, index: int) -> Any:
    try:
        return rec[name]
    except KeyError:
        raise ScoreError(f"record {index} has no {name!r} field (has: {sorted(rec)})") from None
    except TypeError:
        raise ScoreError(f"record {index} is a {type(rec).__name__}, expected a dict") from None


def _as_score(value: Any, name: str, index: int) -> float:
    if value is None:
        return math.nan                                          # explicitly missing
    if isinstance(value, bool) or not isinstance(value, (Real, np.floating, np.integer)):
        raise ScoreError(f"record {index}: {name}={value!r} is not a number")
    v = float(value)
    if math.isinf(v):
        raise ScoreError(f"record {index}: {name}={value!r} is infinite (check the normalisation anchors)")
    return v


@dataclass(frozen=True)
class _Table:
    """Records indexed as value[x][run][task], with each task's family/split."""

    cells: dict[Any, dict[Any, dict[str, float]]]
    runs: list[Any]
    tasks: list[str]
    meta: dict[str, dict[str, Any]]


def _tabulate(records: Iterable[Mapping[str, Any]], key: str, x: str, run: str) -> _Table:
    cells: dict[Any, dict[Any, dict[str, float]]] = {}
    runs: dict[Any, None] = {}
    tasks: dict[str, None] = {}
    meta: dict[str, dict[str, Any]] = {}
    for i, rec in enumerate(records):
        task = _record_value(rec, "task", i)
        r = _record_value(rec, run, i)
        xv = _record_value(rec, x, i)
        v = _as_score(_record_value(rec, key, i), key, i)
        row = cells.setdefault(xv, {}).setdefault(r, {})
        if task in row:
            raise ScoreError(f"record {i} repeats task={task!r}, {run}={r!r}, {x}={xv!r}: each run/{x} of a "
                             f"task must appear once")
        row[task] = v
        runs.setdefault(r, None)
        tasks.setdefault(task, None)
        m = {k: rec[k] for k in ("family", "split") if k in rec}
        seen = meta.setdefault(task, m)
        for k, val in m.items():
            if seen.get(k, val) != val:
                raise ScoreError(f"record {i}: task {task!r} has {k}={val!r} here but {seen[k]!r} elsewhere")
            seen.setdefault(k, val)
    if not cells:
        raise ScoreError("no records to aggregate")
    try:
        run_list = sorted(runs)
    except TypeError:
        run_list = list(runs)
    return _Table(cells=cells, runs=run_list, tasks=sorted(tasks), meta=meta)


def _matrix(table: _Table, row_of: Mapping[Any, Mapping[str, float]]) -> np.ndarray:
    """runs x tasks matrix for one x value; NaN where a run/task pair has no record."""
    m = np.full((len(table.runs), len(table.tasks)), np.nan)
    col = {t: j for j, t in enumerate(table.tasks)}
    for i, r in enumerate(table.runs):
        for task, v in row_of.get(r, {}).items():
            m[i, col[task]] = v
    return m


@dataclass(frozen=True)
class TaskSummary:
    """One task's mean score (over runs and x values) and its mean curve over runs."""

    task: str
    family: str | None
    split: str | None
    mean: float
    curve: dict[Any, float]                                      # x -> mean over runs
    n_runs: int

    def to_dict(self, x: str = "x") -> dict[str, Any]:
        return {"task": self.task, "family": self.family, "split": self.split, "mean": _json_float(self.mean),
                "n_runs": int(self.n_runs),
                "curve": [{x: _plain(k), "mean": _json_float(v)} for k, v in self.curve.items()]}


def _plain(v: Any) -> Any:
    """numpy scalars -> Python scalars (json cannot write numpy.int64)."""
    return v.item() if isinstance(v, np.generic) else v


@dataclass(frozen=True)
class Aggregate:
    """What ``flowdpt eval`` reports: ``curve``, per x value (episode or prompt size) the IQM + CI over the runs x
    tasks matrix (the ``{x: IQMResult}`` mapping the plot functions take), and per-task means."""

    key: str
    x: str
    curve: dict[Any, IQMResult]
    per_task: dict[str, TaskSummary]
    n_boot: int
    ci: float
    seed: int

    def to_dict(self) -> dict[str, Any]:
        """JSON-able (lists of rows, Python scalars, NaN as None) for results.json."""
        return {"key": self.key, "x": self.x,
                "bootstrap": {"n_boot": int(self.n_boot), "ci": float(self.ci), "seed": int(self.seed),
                              "method": "stratified (runs resampled within each task), percentile"},
                "curve": [{self.x: _plain(k), **v.to_dict()} for k, v in self.curve.items()],
                "per_task": {t: s.to_dict(self.x) for t, s in self.per_task.items()}}


def aggregate(records: Iterable[Mapping[str, Any]], key: str = "normalized", *, x: str = "episode",
              run: str = "seed", n_boot: int = 2000, ci: float = 0.95, seed: int = 0) -> Aggregate:
    """Per-x IQM + CI across tasks and runs, and per-task means, from per-episode result dicts such as
    ``{"task", "seed", "episode", "raw", "normalized", "split", "family"}``; ``key`` picks the score, ``x`` the
    curve's axis (``"prompt_size"`` offline) and ``run`` the field that tells runs apart. A missing (task, run, x)
    or a ``None`` score is missing; a duplicate is an error (usually two evaluations merged by mistake). Every x
    uses the same ``seed``, so adding an episode leaves the others' CIs alone."""
    table = _tabulate(records, key, x, run)
    try:
        xs = sorted(table.cells)
    except TypeError:
        xs = list(table.cells)
    curve: dict[Any, IQMResult] = {}
    for xv in xs:
        m = _matrix(table, table.cells[xv])
        if np.all(np.isnan(m)):                                  # only None scores at this x
            continue
        curve[xv] = iqm_ci(m, n_boot=n_boot, ci=ci, seed=seed)

    per_task: dict[str, TaskSummary] = {}
    for task in table.tasks:
        by_x = {xv: np.array([row[task] for row in table.cells[xv].values() if task in row]) for xv in xs}
        task_curve = {xv: float(np.nanmean(v)) if np.any(~np.isnan(v)) else math.nan
                      for xv, v in by_x.items() if v.size}
        every = np.concatenate([v for v in by_x.values() if v.size])
        mean = float(np.nanmean(every)) if np.any(~np.isnan(every)) else math.nan
        n_runs = len({r for xv in xs for r, row in table.cells[xv].items()
                      if task in row and not math.isnan(row[task])})
        meta = table.meta.get(task, {})
        per_task[task] = TaskSummary(task=task, family=meta.get("family"), split=meta.get("split"), mean=mean,
                                     curve=task_curve, n_runs=n_runs)
    return Aggregate(key=key, x=x, curve=curve, per_task=per_task, n_boot=n_boot, ci=ci, seed=seed)


def iqm_episode_range(records: Iterable[Mapping[str, Any]], first: int, last: int, *, key: str = "normalized",
                      x: str = "episode", run: str = "seed", n_boot: int = 2000, ci: float = 0.95,
                      seed: int = 0) -> IQMResult:
    """IQM + CI of each run's mean score over episodes ``first..last`` (inclusive), e.g. episodes 8-10.
    The bootstrap's unit stays one run, so episodes of one run are never independent samples. A run with some
    but not all episodes of the range is an error (its average would cover other episodes than the others')."""
    if last < first:
        raise ScoreError(f"episode range {first}..{last} is empty (last < first)")
    table = _tabulate(records, key, x, run)
    wanted = [xv for xv in table.cells if first <= xv <= last]
    if not wanted:
        raise ScoreError(f"no records with {x} in {first}..{last} (have {x} {sorted(table.cells)})")
    sums = np.zeros((len(table.runs), len(table.tasks)))
    seen = np.zeros((len(table.runs), len(table.tasks)), dtype=int)
    for xv in wanted:
        m = _matrix(table, table.cells[xv])
        ok = ~np.isnan(m)
        sums[ok] += m[ok]
        seen += ok
    incomplete = (seen > 0) & (seen < len(wanted))
    if np.any(incomplete):
        i, j = map(int, np.argwhere(incomplete)[0])
        raise ScoreError(f"task {table.tasks[j]!r} {run}={table.runs[i]!r} has {int(seen[i, j])} of the "
                         f"{len(wanted)} {x}s in {first}..{last} ({sorted(wanted)}); its mean would not be comparable")
    means = np.where(seen > 0, sums / np.maximum(seen, 1), np.nan)
    return iqm_ci(means, n_boot=n_boot, ci=ci, seed=seed)


def group_records(records: Iterable[Mapping[str, Any]], by: str) -> dict[Any, list[Mapping[str, Any]]]:
    """Split records by a field (``"family"``, ``"split"``) to aggregate each group on its own."""
    out: dict[Any, list[Mapping[str, Any]]] = {}
    for i, rec in enumerate(records):
        out.setdefault(_record_value(rec, by, i), []).append(rec)
    return out


def task_means(records: Iterable[Mapping[str, Any]], key: str = "normalized") -> dict[str, float]:
    """Mean score per task over all of its records (seeds and episodes)."""
    acc: dict[str, list[float]] = {}
    for r in records:
        acc.setdefault(r["task"], []).append(float(r[key]))
    return {t: float(np.mean(v)) for t, v in acc.items()}


def run_matrix(records: Iterable[Mapping[str, Any]], key: str = "normalized") -> np.ndarray:
    """(seeds, tasks) matrix of each (task, seed) run's mean score over its episodes; NaN where a run is missing.
    An offline run's episodes are one run, not several: this is what ``iqm_ci`` should see for them."""
    records = list(records)
    tasks, seeds = sorted({r["task"] for r in records}), sorted({r["seed"] for r in records})
    acc: dict[tuple[str, int], list[float]] = {}
    for r in records:
        acc.setdefault((r["task"], r["seed"]), []).append(float(r[key]))
    m = np.full((len(seeds), len(tasks)), np.nan)
    for (t, s), v in acc.items():
        m[seeds.index(s), tasks.index(t)] = np.mean(v)
    return m


def beats(candidate: Mapping[str, float], baseline: Mapping[str, float], tie: float = 0.02) -> bool:
    """Whether per-task means ``candidate`` beat ``baseline`` by more than ``tie`` on the mean, and not by one task's
    noise: paired t > 2, or no task worse by more than ``tie`` (how a suite's mix is picked on its training tasks)."""
    missing = sorted(set(baseline) ^ set(candidate))
    if missing:
        raise ValueError(f"candidate and baseline must score the same tasks; not in both: {missing[:3]}")
    d = np.array([candidate[t] - baseline[t] for t in sorted(baseline)])
    if not len(d) or d.mean() <= tie:
        return False
    se = d.std(ddof=1) / np.sqrt(len(d)) if len(d) > 1 else np.inf
    return bool(d.mean() > 2 * se or d.min() >= -tie)
