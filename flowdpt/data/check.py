"""``flowdpt data check``: validate a dataset directory file by file, one clear line per problem."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import h5py
import numpy as np

from ..errors import DatasetError
from .catalog import load_task_dir
from .format import find_task_dirs, history_files, metadata_path, read_history, read_layout, read_metadata


def check_dataset(root: str | Path, deep: bool = True) -> dict[str, Any]:
    """Check every task directory and file under ``root``. Returns a report with ``ok`` and ``errors``.

    ``deep`` reads every array (NaN/inf checks, episode starts); otherwise only layouts are checked.
    """
    root = Path(root)
    errors: list[str] = []
    tasks, groups, files, episodes, transitions = [], set(), 0, 0, 0
    if not root.is_dir():
        return {"ok": False, "errors": [f"{root}: dataset directory does not exist"], "tasks": 0}
    dirs = list(find_task_dirs(root))
    if not dirs:
        errors.append(f"{root}: no task directories found (expected <task_dir>/<task_dir>.json and *.h5 files)")
    for d in dirs:
        if not metadata_path(d).exists():
            errors.append(f"{d}: no metadata file {metadata_path(d).name}")
            continue
        try:
            read_metadata(d)
        except DatasetError as e:
            errors.append(str(e))
            continue
        bad_here = False
        for p in history_files(d):
            try:
                if deep:
                    read_history(p)
                else:
                    with h5py.File(p, "r") as f:
                        read_layout(f, str(p))
            except DatasetError as e:
                errors.append(str(e))
                bad_here = True
            except OSError as e:
                errors.append(f"{p}: not a readable HDF5 file ({e})")
                bad_here = True
        for p in d.glob("*.partial"):
            errors.append(f"{p}: a half-written file (an interrupted collection); rerun `flowdpt collect` to redo it")
        if bad_here:
            continue
        try:
            td = load_task_dir(d, use_cache=False)
        except DatasetError as e:
            errors.append(str(e))
            continue
        if not np.all(np.isfinite(td.obs_std)) or np.any(np.asarray(td.obs_std) < 0):
            errors.append(f"{d}: obs_std in the metadata is not finite and non-negative")
        tasks.append({"task": td.name, "group": td.group, "split": td.split, "obs_dim": td.obs_dim,
                      "action_dim": td.action_dim, "files": len(td.files), "episodes": td.episodes,
                      "transitions": td.transitions})
        groups.add(td.group)
        files += len(td.files)
        episodes += td.episodes
        transitions += td.transitions
    return {"ok": not errors, "root": str(root), "tasks": len(tasks), "groups": len(groups), "files": files,
            "episodes": episodes, "transitions": transitions, "errors": errors, "per_task": tasks}
