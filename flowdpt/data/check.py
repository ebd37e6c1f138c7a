"""``flowdpt data check``: validate a dataset directory file by file, one clear line per problem."""
from __future__ import annotations

import errno
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from ..atomic import fsync_dir, fsync_tree
from ..errors import DatasetError
from ..locks import exclusive
from .authors import read_stats_json
from .catalog import check_group_dims, load_task_dir, summary
from .format import (find_task_dirs, history_files, metadata_path, open_h5, read_history, read_layout, read_metadata,
                     task_complete)


def _noted(errors: list[str], fn, *args, **kw) -> Any:
    """``fn(*args, **kw)``; None where it raises a DatasetError, whose message is added to ``errors``."""
    try:
        return fn(*args, **kw)
    except DatasetError as e:
        errors.append(str(e))
        return None


def check_dataset(root: str | Path, deep: bool = True) -> dict[str, Any]:
    """Check every task directory and file under ``root``: a report with ``ok`` and ``errors``. ``deep`` reads
    every array (NaN/inf checks, episode starts); otherwise only layouts are checked."""
    root = Path(root)
    errors: list[str] = []
    loaded = []
    if not root.is_dir():
        return {"ok": False, "errors": [f"{root}: dataset directory does not exist"], "tasks": 0}
    dirs = list(find_task_dirs(root))
    stats = _noted(errors, read_stats_json, root) or {}  # the authors' layout: statistics at the root
    if not dirs:
        errors.append(f"{root}: no task directories found (expected <task_dir>/<task_dir>.json and *.h5 files)")
    for d in dirs:
        if not metadata_path(d).exists():
            errors.append(f"{d}: no metadata file {metadata_path(d).name}")
            continue
        if _noted(errors, read_metadata, d) is None:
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
        errors += [f"{p}: a half-written file (an interrupted collection); rerun `flowdpt collect` to redo it"
                   for p in d.glob("*.partial")]
        if bad_here:
            continue
        td = _noted(errors, load_task_dir, d, use_cache=False, root_stats=stats, root=root, values=False)
        if td is None:  # its files were read above if deep
            continue
        if not np.all(np.isfinite(td.obs_std)) or np.any(np.asarray(td.obs_std) < 0):
            errors.append(f"{d}: obs_std in the metadata is not finite and non-negative")
        loaded.append(td)
    _noted(errors, check_group_dims, loaded)
    counts = summary(loaded)
    per_task = counts.pop("per_task")
    return {"ok": not errors, "root": str(root), **counts, "errors": errors, "per_task": per_task}


MERGING = ".merging"   # a task being copied into the merged folder (a unique name per try)
MERGED = ".merged"     # a source task of a --move across file systems, already in the merged folder


def merge_datasets(out: str | Path, sources: list[str | Path], move: bool = False) -> int:
    """Gather the complete task directories of several collection shards under ``out`` (same relative paths);
    a task complete in two places is an error unless the copies hold the same files. A kill loses nothing and
    the same command finishes the merge: a task is where it was or complete in ``out``. ``move`` renames a task
    into place (across file systems: copied, made durable, renamed, and only then removed from its source)."""
    out = Path(out)
    with exclusive(out, f"flowdpt data merge{' --move' if move else ''}"):
        _recover(out, list(map(Path, sources)))
        merged = 0
        for src in map(Path, sources):
            if not src.is_dir():
                raise DatasetError(f"{src}: no such dataset directory")
            for d in find_task_dirs(src):
                merged += _merge_task(d, out / d.relative_to(src), move)
        return merged


def _is_temp(p: Path) -> bool:
    return p.is_dir() and not p.is_symlink() and p.name.endswith((MERGING, MERGED))


def _recover(out: Path, sources: list[Path]) -> None:
    """Finish or undo a killed merge: a complete copy in ``out`` goes onto its task (unless there already), a
    partial one is removed, and so is a moved source's leftover (its task reached ``out`` before)."""
    for tmp in sorted(p for p in out.rglob(f"*{MERGING}") if _is_temp(p)):
        stem = tmp.name[: -len(MERGING)]
        dest = tmp.with_name(stem[1:].rsplit(".", 1)[0] if stem.startswith(".") else stem)  # .NAME.TOKEN or NAME
        if not dest.exists() and task_complete(tmp, name=dest.name):
            tmp.rename(dest)
            print(f"data merge: {dest} recovered from an interrupted merge", flush=True)
        else:
            shutil.rmtree(tmp)
        fsync_dir(tmp.parent)
    for src in sources:
        for left in sorted(p for p in src.rglob(f"*{MERGED}") if _is_temp(p)) if src.is_dir() else ():
            shutil.rmtree(left)


def _merge_task(d: Path, dest: Path, move: bool) -> int:
    mp = metadata_path(d)
    meta = json.loads(mp.read_text()) if mp.exists() else {}
    if not meta.get("complete"):
        raise DatasetError(f"{d}: not a complete task (its collection did not finish); rerun that shard's "
                           f"`flowdpt collect` first")
    if dest.exists():
        old = json.loads(metadata_path(dest).read_text()) if metadata_path(dest).exists() else {}
        if old.get("files") != meta.get("files"):
            raise DatasetError(f"{dest} exists and differs from {d}: two shards collected the same task")
        if move:  # a move killed after its copy was in place: the source's copy is the one left to remove
            _remove_source(d)
        return 0
    dest.parent.mkdir(parents=True, exist_ok=True)
    if move:
        try:
            os.rename(d, dest)  # one step: the task is in the source or in out, never in between
            fsync_dir(dest.parent)
            fsync_dir(d.parent)
            return 1
        except OSError as e:
            if e.errno != errno.EXDEV:
                raise
    tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.", suffix=MERGING, dir=dest.parent))
    shutil.copytree(d, tmp, dirs_exist_ok=True)
    fsync_tree(tmp)
    tmp.rename(dest)
    fsync_dir(dest.parent)
    if move:  # across file systems: out holds the task durably; only now does the source go
        _remove_source(d)
    return 1


def _remove_source(d: Path) -> None:
    """Rename first, so that a kill during the removal leaves a ``.merged`` folder, not a torn task."""
    left = Path(tempfile.mkdtemp(prefix=f".{d.name}.", suffix=MERGED, dir=d.parent))
    os.replace(d, left)
    fsync_dir(d.parent)
    shutil.rmtree(left)
