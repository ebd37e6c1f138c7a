"""The HDF5 learning-history format of the authors' release, and the per-task metadata JSON.

One ``.h5`` file holds one learning history (consecutive episodes of one task), split into HDF5 groups named
``"start-end"`` (global step indices, ``end`` inclusive) of at most 10,000 steps. A task directory holds its
files and ``<basename(dir)>.json``.
"""
from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import h5py
import numpy as np

from ..errors import DatasetError

GROUP_SIZE = 10_000
OBS_KEY, ACT_KEY, REW_KEY, STEP_KEY = "proprio_observation", "action", "reward", "step_num"
DEMO_KEYS = ("demonstrator_action", "demonstrator_actions", "expert_action")  # ours first, then the authors'
_GROUP_RE = re.compile(r"^(\d+)-(\d+)$")


def write_history(path: str | Path, observations: np.ndarray, actions: np.ndarray, rewards: np.ndarray,
                  step_nums: np.ndarray, demonstrator_actions: np.ndarray, *, group_size: int = GROUP_SIZE,
                  attrs: dict[str, Any] | None = None) -> None:
    """Write one history atomically: to ``<path>.partial``, then renamed, so a crash never leaves a file
    that looks complete."""
    path = Path(path)
    n = len(observations)
    arrays = {OBS_KEY: np.asarray(observations, np.float32), ACT_KEY: np.asarray(actions, np.float32),
              REW_KEY: np.asarray(rewards, np.float32).reshape(-1), STEP_KEY: np.asarray(step_nums, np.int32),
              DEMO_KEYS[0]: np.asarray(demonstrator_actions, np.float32)}
    for k, v in arrays.items():
        if len(v) != n:
            raise DatasetError(f"{path}: {k} has {len(v)} rows but {OBS_KEY} has {n}")
    tmp = path.with_name(path.name + ".partial")
    with h5py.File(tmp, "w") as f:
        for start in range(0, n, group_size):
            end = min(start + group_size, n)
            g = f.create_group(f"{start}-{end - 1}")
            for k, v in arrays.items():
                g.create_dataset(k, data=v[start:end])
        for k, v in (attrs or {}).items():
            f.attrs[k] = v
    os.replace(tmp, path)


@dataclass
class HistoryLayout:
    """Where each global step of a file lives: sorted group names and their [start, stop) ranges."""

    groups: list[str]
    starts: np.ndarray
    stops: np.ndarray
    demo_key: str
    obs_dim: int
    action_dim: int

    @property
    def length(self) -> int:
        return int(self.stops[-1]) if len(self.stops) else 0


def read_layout(f: h5py.File, name: str = "") -> HistoryLayout:
    """Parse and check group names and keys; raise one clear DatasetError naming the file and the fault."""
    name = name or f.filename
    parsed = []
    for g in f.keys():
        m = _GROUP_RE.match(g)
        if not m:
            raise DatasetError(f"{name}: group {g!r} is not named 'start-end'")
        parsed.append((int(m.group(1)), int(m.group(2)), g))
    if not parsed:
        raise DatasetError(f"{name}: file has no 'start-end' groups")
    parsed.sort()
    expect, demo_key, dims = 0, None, None
    for start, end, g in parsed:
        if start != expect:
            raise DatasetError(f"{name}: group {g!r} starts at {start}, expected {expect} (gap or overlap)")
        grp = f[g]
        for k in (OBS_KEY, ACT_KEY, REW_KEY, STEP_KEY):
            if k not in grp:
                raise DatasetError(f"{name}: group {g!r} has no {k!r} dataset")
        key = next((k for k in DEMO_KEYS if k in grp), None)
        if key is None:
            raise DatasetError(f"{name}: group {g!r} has no demonstrator action (looked for {', '.join(DEMO_KEYS)})")
        if demo_key is not None and key != demo_key:  # readers use one key per file
            raise DatasetError(f"{name}: group {g!r} stores the demonstrator action as {key!r}, "
                               f"earlier groups as {demo_key!r}")
        demo_key = key
        n = end - start + 1  # `end` is inclusive
        for k in (OBS_KEY, ACT_KEY, REW_KEY, STEP_KEY, key):
            if grp[k].shape[0] != n:
                raise DatasetError(f"{name}: group {g!r}: {k!r} has {grp[k].shape[0]} rows, "
                                   f"but the group name says {n}")
        d = (grp[OBS_KEY].shape[1:], grp[ACT_KEY].shape[1:], grp[key].shape[1:])
        if len(d[0]) != 1 or len(d[1]) != 1 or d[1] != d[2]:
            raise DatasetError(f"{name}: group {g!r}: expected 2-D observation/action arrays with matching "
                               f"action and demonstrator-action widths, got {d}")
        if dims is not None and d != dims:
            raise DatasetError(f"{name}: group {g!r}: shapes {d} differ from the first group's {dims}")
        dims = d
        expect = end + 1
    return HistoryLayout(groups=[g for _, _, g in parsed], starts=np.array([s for s, _, _ in parsed]),
                         stops=np.array([e + 1 for _, e, _ in parsed]), demo_key=demo_key,
                         obs_dim=int(dims[0][0]), action_dim=int(dims[1][0]))


def read_history(path: str | Path, check: bool = True) -> dict[str, np.ndarray]:
    """Read a whole history into memory as ``observation, action, reward, step_num, demonstrator_action``."""
    with h5py.File(path, "r") as f:
        lay = read_layout(f, str(path))
        cat = lambda k: np.concatenate([f[g][k][()] for g in lay.groups])  # noqa: E731
        out = {"observation": cat(OBS_KEY).astype(np.float32), "action": cat(ACT_KEY).astype(np.float32),
               "reward": cat(REW_KEY).astype(np.float32).reshape(-1),
               "step_num": cat(STEP_KEY).astype(np.int64).reshape(-1),
               "demonstrator_action": cat(lay.demo_key).astype(np.float32)}
    if check:
        check_history(out, str(path))
    return out


def check_history(h: dict[str, np.ndarray], name: str) -> None:
    if len(h["step_num"]) and h["step_num"][0] != 0:
        raise DatasetError(f"{name}: the history must start at an episode start (step_num[0] == 0), "
                           f"got {h['step_num'][0]}")
    for k in ("observation", "action", "reward", "demonstrator_action"):
        bad = ~np.isfinite(h[k])
        if bad.any():
            row = int(np.argwhere(bad)[0][0])
            raise DatasetError(f"{name}: {k} has {int(bad.sum())} NaN/inf values (first at step {row})")


def episode_starts(step_num: np.ndarray) -> np.ndarray:
    """Global indices where an episode starts (``step_num == 0``), vectorised."""
    return np.flatnonzero(np.asarray(step_num) == 0)


# ---------------------------------------------------------------------------------------- metadata JSON
def metadata_path(task_dir: str | Path) -> Path:
    task_dir = Path(task_dir)
    return task_dir / f"{task_dir.name}.json"


def write_json_atomic(path: str | Path, obj: Any) -> None:
    path = Path(path)
    tmp = path.with_name(path.name + ".partial")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=False))
    os.replace(tmp, path)


def read_metadata(task_dir: str | Path) -> dict[str, Any]:
    p = metadata_path(task_dir)
    if not p.exists():
        raise DatasetError(f"{task_dir}: no metadata file {p.name} (every task directory needs <dirname>.json)")
    try:
        meta = json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise DatasetError(f"{p}: not valid JSON ({e})") from e
    if "task_name" not in meta:
        raise DatasetError(f"{p}: metadata has no 'task_name'")
    return meta


def find_task_dirs(root: str | Path) -> Iterator[Path]:
    """Every directory under ``root`` that holds ``.h5`` files or its own ``<dirname>.json``."""
    root = Path(root)
    for d in sorted({p.parent for p in root.rglob("*.h5")} | {p.parent for p in root.rglob("*.json")
                                                             if p.stem == p.parent.name}):
        yield d


def history_files(task_dir: str | Path) -> list[Path]:
    return sorted(Path(task_dir).glob("*.h5"))
