"""The HDF5 learning-history format of the authors' release, and the per-task metadata JSON.

One ``.h5`` file holds one learning history (consecutive episodes of one task), split into HDF5 groups named
``"start-end"`` (global step indices, ``end`` inclusive) of at most 10,000 steps. A task directory holds its
files and ``<basename(dir)>.json``.
"""
from __future__ import annotations

import hashlib
import json
import re
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Iterable

import h5py
import numpy as np

from ..atomic import atomic_path, atomic_write
from ..errors import DatasetError, first_line

GROUP_SIZE = 10_000
OBS_KEY, ACT_KEY, REW_KEY, STEP_KEY = "proprio_observation", "action", "reward", "step_num"
DEMO_KEYS = ("demonstrator_action", "demonstrator_actions", "expert_action")  # ours first, then the authors'
_GROUP_RE = re.compile(r"^(\d+)-(\d+)$")


def write_history(path: str | Path, observations: np.ndarray, actions: np.ndarray, rewards: np.ndarray,
                  step_nums: np.ndarray, demonstrator_actions: np.ndarray, *, group_size: int = GROUP_SIZE,
                  attrs: dict[str, Any] | None = None) -> None:
    """Write one history atomically (a unique ``.partial`` temp file, fsynced, then renamed), so a crash
    or a power loss never leaves a file that looks complete."""
    path = Path(path)
    n = len(observations)
    arrays = {OBS_KEY: np.asarray(observations, np.float32), ACT_KEY: np.asarray(actions, np.float32),
              REW_KEY: np.asarray(rewards, np.float32).reshape(-1), STEP_KEY: np.asarray(step_nums, np.int32),
              DEMO_KEYS[0]: np.asarray(demonstrator_actions, np.float32)}
    for k, v in arrays.items():
        if len(v) != n:
            raise DatasetError(f"{path}: {k} has {len(v)} rows but {OBS_KEY} has {n}")
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        for start in range(0, n, group_size):
            end = min(start + group_size, n)
            g = f.create_group(f"{start}-{end - 1}")
            for k, v in arrays.items():
                g.create_dataset(k, data=v[start:end])
        for k, v in (attrs or {}).items():
            f.attrs[k] = v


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


@contextmanager
def open_h5(path: str | Path) -> Iterator[h5py.File]:
    """``h5py.File(path, "r")`` whose failures, there and in the block, are one DatasetError naming the file:
    a torn or bit-flipped file makes h5py raise OSError, KeyError, RuntimeError or ValueError from anywhere."""
    try:
        with h5py.File(path, "r") as f:
            yield f
    except DatasetError:
        raise
    except (OSError, KeyError, RuntimeError, ValueError, TypeError, IndexError) as e:
        raise DatasetError(f"{path}: not a readable HDF5 file ({first_line(e)})") from None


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
            ds = grp[k]
            if not isinstance(ds, h5py.Dataset):
                raise DatasetError(f"{name}: group {g!r}: {k!r} is not a dataset")
            if ds.dtype.kind not in "biuf" or (k == STEP_KEY and ds.dtype.kind not in "iuf"):
                raise DatasetError(f"{name}: group {g!r}: {k!r} has dtype {ds.dtype}, expected a real number type")
            if len(ds.shape) == 0 or ds.shape[0] != n:
                raise DatasetError(f"{name}: group {g!r}: {k!r} has {ds.shape[0] if ds.shape else 0} rows, "
                                   f"but the group name says {n}")
            if k in (REW_KEY, STEP_KEY) and ds.shape[1:] not in ((), (1,)):
                raise DatasetError(f"{name}: group {g!r}: {k!r} has shape {ds.shape}, expected ({n},) or ({n}, 1)")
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
    with open_h5(path) as f:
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


def file_sha256(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes: collect records it per history, readers compare it (a flipped bit in
    an array is valid HDF5 holding a wrong number; only a checksum tells)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def verify_sha256(path: str | Path, expected: str | None) -> None:
    """Raise a DatasetError naming ``path`` unless its SHA-256 is ``expected`` (None: nothing recorded)."""
    if expected is not None and file_sha256(path) != expected:
        raise DatasetError(f"{path}: contents differ from the sha256 recorded in the task metadata "
                           f"(the file is corrupted or was changed after collection)")


def episode_starts(step_num: np.ndarray) -> np.ndarray:
    """Global indices where an episode starts (``step_num == 0``), vectorised."""
    return np.flatnonzero(np.asarray(step_num) == 0)


# ---------------------------------------------------------------------------------------- metadata JSON
def metadata_path(task_dir: str | Path) -> Path:
    task_dir = Path(task_dir)
    return task_dir / f"{task_dir.name}.json"


def write_json_atomic(path: str | Path, obj: Any, indent: int = 2) -> None:
    """Write ``obj`` as JSON atomically and durably, refusing a symbolic link at ``path``."""
    atomic_write(path, json.dumps(obj, indent=indent, sort_keys=False))


def read_metadata(task_dir: str | Path) -> dict[str, Any]:
    p = metadata_path(task_dir)
    if not p.exists():
        raise DatasetError(f"{task_dir}: no metadata file {p.name} (every task directory needs <dirname>.json)")
    try:
        meta = json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(f"{p}: not valid JSON ({e})") from None
    except OSError as e:
        raise DatasetError(f"{p}: cannot read the metadata file ({first_line(e)})") from None
    if not isinstance(meta, dict):
        raise DatasetError(f"{p}: metadata is a JSON {type(meta).__name__}, expected an object")
    if "task_name" not in meta:
        raise DatasetError(f"{p}: metadata has no 'task_name'")
    check_metadata_types(meta, p)
    return meta


_NUM = (int, float)
_META_TYPES: dict[str, tuple[str, Any]] = {  # field: (what it must be, test); absent or null fields are fine
    "task_name": ("a non-empty string", lambda v: isinstance(v, str) and v != ""),
    "group_name": ("a non-empty string", lambda v: isinstance(v, str) and v != ""),
    "split": ("a string", lambda v: isinstance(v, str)), "type": ("a string", lambda v: isinstance(v, str)),
    "domain": ("a string", lambda v: isinstance(v, str)),
    "reward_scale": ("a finite number", lambda v: _finite_number(v)),
    "episode_sparsity": ("a finite number", lambda v: _finite_number(v)),
    "action_dim": ("a positive integer", lambda v: isinstance(v, int) and not isinstance(v, bool) and v > 0),
    "observation_shape": ("an object like {\"proprio\": [dim]}",
                          lambda v: isinstance(v, dict) and (v.get("proprio") is None or (
                              isinstance(v["proprio"], list) and len(v["proprio"]) == 1
                              and isinstance(v["proprio"][0], int) and v["proprio"][0] > 0))),
    "obs_mean": ("a list of finite numbers", lambda v: _finite_list(v)),
    "obs_std": ("a list of finite numbers >= 0", lambda v: _finite_list(v) and min(v, default=0) >= 0),
    "files": ("an object {file name: {...}}", lambda v: isinstance(v, dict) and all(isinstance(x, dict)
                                                                                    for x in v.values())),
}


def _finite_number(v: Any) -> bool:
    return isinstance(v, _NUM) and not isinstance(v, bool) and bool(np.isfinite(v))


def _finite_list(v: Any) -> bool:
    return isinstance(v, list) and all(_finite_number(x) for x in v)


def check_metadata_types(meta: dict[str, Any], where: str | Path) -> None:
    """Each known field, where present, has the type readers rely on: a wrong one is a DatasetError naming
    the file and the field, not a TypeError deep inside training."""
    for k, (what, ok) in _META_TYPES.items():
        if meta.get(k) is not None and not ok(meta[k]):
            raise DatasetError(f"{where}: metadata field {k!r} must be {what}, got {json.dumps(meta[k])[:80]}")


def check_listed_files(task_dir: str | Path, meta: dict[str, Any], files: Iterable[Path]) -> None:
    """Where the metadata lists its history files (ours does; the authors' release does not), the directory
    must hold exactly those: a missing or extra history is an error, not a silently different dataset."""
    listed = meta.get("files")
    if not listed:
        return
    have = {p.name for p in files}
    missing, extra = sorted(set(listed) - have), sorted(have - set(listed))
    if missing:
        raise DatasetError(f"{Path(task_dir) / missing[0]}: listed in the task metadata but missing")
    if extra:
        raise DatasetError(f"{Path(task_dir) / extra[0]}: a history file the task metadata does not list")


def find_task_dirs(root: str | Path) -> Iterator[Path]:
    """Every directory under ``root`` that holds ``.h5`` files or its own ``<dirname>.json``."""
    root = Path(root)
    for d in sorted({p.parent for p in root.rglob("*.h5")} | {p.parent for p in root.rglob("*.json")
                                                             if p.stem == p.parent.name}):
        yield d


def history_files(task_dir: str | Path) -> list[Path]:
    return sorted(Path(task_dir).glob("*.h5"))
