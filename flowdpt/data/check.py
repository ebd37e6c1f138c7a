"""``flowdpt data check``: validate a dataset directory file by file, one clear line per problem."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..errors import DatasetError
from .authors import read_stats_json
from .catalog import check_group_dims, load_task_dir
from .format import find_task_dirs, history_files, metadata_path, open_h5, read_history, read_layout, read_metadata


def check_dataset(root: str | Path, deep: bool = True) -> dict[str, Any]:
    """Check every task directory and file under ``root``. Returns a report with ``ok`` and ``errors``.

    ``deep`` reads every array (NaN/inf checks, episode starts); otherwise only layouts are checked.
    """
    root = Path(root)
    errors: list[str] = []
    tasks, groups, files, episodes, transitions, loaded = [], set(), 0, 0, 0, []
    if not root.is_dir():
        return {"ok": False, "errors": [f"{root}: dataset directory does not exist"], "tasks": 0}
    dirs = list(find_task_dirs(root))
    try:
        stats = read_stats_json(root)  # the authors' layout: statistics at the root
    except DatasetError as e:
        errors.append(str(e))
        stats = {}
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
                if not p.is_file():
                    raise DatasetError(f"{p}: not a regular file")
                if deep:
                    read_history(p)
                else:
                    with open_h5(p) as f:
                        read_layout(f, str(p))
            except DatasetError as e:
                errors.append(str(e))
                bad_here = True
        for p in d.glob("*.partial"):
            errors.append(f"{p}: a half-written file (an interrupted collection); rerun `flowdpt collect` to redo it")
        if bad_here:
            continue
        try:
            td = load_task_dir(d, use_cache=False, root_stats=stats, root=root, values=False)  # read above if deep
        except DatasetError as e:
            errors.append(str(e))
            continue
        if not np.all(np.isfinite(td.obs_std)) or np.any(np.asarray(td.obs_std) < 0):
            errors.append(f"{d}: obs_std in the metadata is not finite and non-negative")
        loaded.append(td)
        tasks.append({"task": td.name, "group": td.group, "split": td.split, "obs_dim": td.obs_dim,
                      "action_dim": td.action_dim, "files": len(td.files), "episodes": td.episodes,
                      "transitions": td.transitions})
        groups.add(td.group)
        files += len(td.files)
        episodes += td.episodes
        transitions += td.transitions
    try:
        check_group_dims(loaded)
    except DatasetError as e:
        errors.append(str(e))
    return {"ok": not errors, "root": str(root), "tasks": len(tasks), "groups": len(groups), "files": files,
            "episodes": episodes, "transitions": transitions, "errors": errors, "per_task": tasks}


def merge_datasets(out: str | Path, sources: list[str | Path], move: bool = False) -> int:
    """Gather the complete task directories of several collection shards under ``out`` (same relative
    paths). A task found complete in two places is an error unless the copies hold the same files."""
    import json
    import shutil
    out = Path(out)
    merged = 0
    for src in map(Path, sources):
        if not src.is_dir():
            raise DatasetError(f"{src}: no such dataset directory")
        for d in find_task_dirs(src):
            mp = metadata_path(d)
            meta = json.loads(mp.read_text()) if mp.exists() else {}
            if not meta.get("complete"):
                raise DatasetError(f"{d}: not a complete task (its collection did not finish); rerun that shard's "
                                   f"`flowdpt collect` first")
            dest = out / d.relative_to(src)
            if dest.exists():
                old = json.loads(metadata_path(dest).read_text()) if metadata_path(dest).exists() else {}
                if old.get("files") == meta.get("files"):
                    continue
                raise DatasetError(f"{dest} exists and differs from {d}: two shards collected the same task")
            dest.parent.mkdir(parents=True, exist_ok=True)
            tmp = dest.with_name(dest.name + ".merging")
            shutil.rmtree(tmp, ignore_errors=True)
            if move:
                shutil.move(str(d), str(tmp))
            else:
                shutil.copytree(d, tmp)
            tmp.rename(dest)
            merged += 1
    return merged
