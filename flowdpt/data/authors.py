"""The authors' dataset-level statistics, ``<root>/stats.json`` (REFERENCE.md §2.4): per task ``obs_mean``,
``obs_std`` (ddof 1 over every row, as ours), ``acs_mean``, ``acs_std``. Their per-task JSON has none, so a
directory as they ship it takes them from here rather than recomputing them over hundreds of millions of rows."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import DatasetError

STATS_FILE = "stats.json"


def read_stats_json(root: str | Path) -> dict[str, dict[str, Any]]:
    """``{task_name: {obs_mean, obs_std, ...}}`` from ``root/stats.json`` ({} if none); damage is a DatasetError."""
    p = Path(root) / STATS_FILE
    if not p.is_file():
        return {}
    try:
        stats = json.loads(p.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise DatasetError(f"{p}: not a readable JSON file ({type(e).__name__})") from None
    if not isinstance(stats, dict):
        raise DatasetError(f"{p}: expected an object {{task name: {{obs_mean, obs_std, ...}}}}")
    for task, s in stats.items():
        if not isinstance(s, dict):
            raise DatasetError(f"{p}: task {task!r}: expected an object with obs_mean and obs_std")
        for k in ("obs_mean", "obs_std"):
            v = s.get(k)
            ok = isinstance(v, list) and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)
            if not ok or not np.all(np.isfinite(v)) or (k == "obs_std" and min(v, default=0) < 0):
                raise DatasetError(f"{p}: task {task!r}: {k} must be a list of finite numbers"
                                   f"{' >= 0' if k == 'obs_std' else ''}")
    return stats


def stats_for(stats: dict[str, dict[str, Any]], task: str, obs_dim: int, root: str | Path
              ) -> tuple[np.ndarray, np.ndarray] | None:
    """The (obs_mean, obs_std) stats.json holds for ``task``, checked against its width, or None."""
    s = stats.get(task)
    if s is None:
        return None
    mean, std = np.asarray(s["obs_mean"], np.float64), np.asarray(s["obs_std"], np.float64)
    if mean.shape != (obs_dim,) or std.shape != (obs_dim,):
        raise DatasetError(f"{Path(root) / STATS_FILE}: task {task!r}: obs_mean/obs_std have {mean.size}/{std.size} "
                           f"entries, its files hold {obs_dim}-dimensional observations")
    return mean, std
