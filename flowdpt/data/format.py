"""The HDF5 learning-history format of the authors' release, and the per-task metadata JSON. One ``.h5`` file
holds one learning history (consecutive episodes of one task) in groups named ``"start-end"`` (global steps,
``end`` inclusive) of at most 10,000 steps; a task directory holds them and ``<dirname>.json``."""
from __future__ import annotations

import json
import re
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Iterable

import h5py
import numpy as np

from ..atomic import atomic_path, atomic_write, file_sha256  # noqa: F401 (file_sha256: also this module's API)
from ..errors import DatasetError, first_line

GROUP_SIZE = 10_000
OBS_KEY, ACT_KEY, REW_KEY, STEP_KEY = "proprio_observation", "action", "reward", "step_num"
DEMO_KEYS = ("demonstrator_action", "demonstrator_actions", "expert_action")  # ours first, then the authors'
_GROUP_RE = re.compile(r"^(\d+)-(\d+)$")


def write_history(path: str | Path, observations: np.ndarray, actions: np.ndarray, rewards: np.ndarray,
                  step_nums: np.ndarray, demonstrator_actions: np.ndarray, *, group_size: int = GROUP_SIZE,
                  attrs: dict[str, Any] | None = None) -> None:
    """Write one history atomically (``atomic_path``): a crash never leaves a file that looks complete."""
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
        f.attrs.update(attrs or {})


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


def refuse_external(f: h5py.File, name: str = "") -> None:
    """A history must hold its own data: an HDF5 external link, external storage or a virtual dataset would
    pull another local file (anything the user can read) into the training data."""
    name = name or f.filename
    todo = [f]
    while todo:
        grp = todo.pop()
        for k in grp:
            link = grp.get(k, getlink=True)
            where = f"{grp.name.rstrip('/')}/{k}"
            if isinstance(link, h5py.ExternalLink):
                raise DatasetError(f"{name}: {where} is an HDF5 external link to {link.filename}; a history must "
                                   f"hold its data itself")
            if isinstance(link, h5py.SoftLink):
                continue  # a path inside this file: checked where it points
            obj = grp.get(k)
            if isinstance(obj, h5py.Group):
                todo.append(obj)
            elif isinstance(obj, h5py.Dataset) and (obj.external or obj.is_virtual):
                how = "external storage" if obj.external else "a virtual dataset"
                raise DatasetError(f"{name}: dataset {where} uses {how} (data in other files); a history must "
                                   f"hold its data itself")


def read_layout(f: h5py.File, name: str = "") -> HistoryLayout:
    """Parse and check group names and keys (refusing links to other files first): one DatasetError per fault."""
    name = name or f.filename
    refuse_external(f, name)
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


def read_history(path: str | Path) -> dict[str, np.ndarray]:
    """Read and check a whole history: ``observation, action, reward, step_num, demonstrator_action``."""
    with open_h5(path) as f:
        lay = read_layout(f, str(path))
        cat = lambda k: np.concatenate([f[g][k][()] for g in lay.groups])  # noqa: E731
        steps = cat(STEP_KEY).reshape(-1)
        check_values(str(path), "step_num", steps)  # before the cast to integers hides NaN or -1.5
        out = {"observation": cat(OBS_KEY).astype(np.float32), "action": cat(ACT_KEY).astype(np.float32),
               "reward": cat(REW_KEY).astype(np.float32).reshape(-1), "step_num": steps.astype(np.int64),
               "demonstrator_action": cat(lay.demo_key).astype(np.float32)}
    if len(out["step_num"]) and out["step_num"][0] != 0:
        raise DatasetError(f"{path}: the history must start at an episode start (step_num[0] == 0), "
                           f"got {out['step_num'][0]}")
    for k in ("observation", "action", "reward", "demonstrator_action", "step_num"):
        check_values(str(path), k, out[k])
    return out


_VALUE_NAMES = {OBS_KEY: "observation", ACT_KEY: "action", REW_KEY: "reward", STEP_KEY: "step_num"}


def check_values(name: str, key: str, v: np.ndarray, offset: int = 0) -> None:
    """Check one array of a history: finite, and ``step_num`` whole numbers >= 0 (the step in its episode);
    ``offset`` is ``v[0]``'s global step. Used by the in-RAM reader and by the index build the lazy one relies on."""
    key = _VALUE_NAMES.get(key, "demonstrator_action" if key in DEMO_KEYS else key)
    if v.dtype.kind == "f":
        bad = ~np.isfinite(v)
        if bad.any():
            row = offset + int(np.argwhere(bad)[0][0])
            raise DatasetError(f"{name}: {key} has {int(bad.sum())} NaN/inf values (first at step {row})")
    if key == "step_num":
        bad = (v < 0) | (v != np.floor(v)) if v.dtype.kind == "f" else v < 0
        if bad.any():
            row = int(np.argwhere(bad)[0][0])
            raise DatasetError(f"{name}: step_num must hold whole numbers >= 0 (the step within its episode), "
                               f"got {v[row]} at step {offset + row}")


def check_file_values(f: h5py.File, lay: HistoryLayout, name: str) -> None:
    """Every value of every array of an open history, one group at a time (memory stays one group's)."""
    for g, start in zip(lay.groups, lay.starts):
        for k in (OBS_KEY, ACT_KEY, REW_KEY, STEP_KEY, lay.demo_key):
            check_values(name, k, f[g][k][()], int(start))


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


def _finite_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and bool(np.isfinite(v))


def _finite_list(v: Any) -> bool:
    return isinstance(v, list) and all(_finite_number(x) for x in v)


def _count(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= 0


_SHA_RE = re.compile(r"^[0-9a-f]{64}$")
_META_TYPES: dict[str, tuple[str, Any]] = {  # field: (what it must be, test); absent or null fields are fine
    **dict.fromkeys(("task_name", "group_name"), ("a non-empty string", lambda v: isinstance(v, str) and v != "")),
    "split": ("'train' or 'test'", lambda v: v in ("train", "test")),
    **dict.fromkeys(("type", "domain", "action_type"), ("a string", lambda v: isinstance(v, str))),
    "episode_length": ("a positive integer", lambda v: _count(v) and v > 0),
    **dict.fromkeys(("reward_scale", "episode_sparsity"), ("a finite number > 0",
                                                          lambda v: _finite_number(v) and v > 0)),
    "action_dim": ("a positive integer", lambda v: _count(v) and v > 0),
    "observation_shape": ("an object like {\"proprio\": [dim]}",
                          lambda v: isinstance(v, dict) and (v.get("proprio") is None or (
                              isinstance(v["proprio"], list) and len(v["proprio"]) == 1
                              and _count(v["proprio"][0]) and v["proprio"][0] > 0))),
    "obs_mean": ("a list of finite numbers", _finite_list), "acs_mean": ("a list of finite numbers", _finite_list),
    **dict.fromkeys(("obs_std", "acs_std"), ("a list of finite numbers >= 0",
                                             lambda v: _finite_list(v) and min(v, default=0) >= 0)),
    **{k: ("a finite number", _finite_number) for k in (
        "random_score", "demonstrator_score", "expert_score", "reference_random_score", "reference_expert_score")},
    **{k: ("a finite number >= 0", lambda v: _finite_number(v) and v >= 0)
       for k in ("random_score_std", "demonstrator_score_std")},
    **{k: ("a number in [0, 1]", lambda v: _finite_number(v) and 0 <= v <= 1)
       for k in ("random_success", "demonstrator_success")},
    "transitions": ("an integer >= 0", _count),
    "complete": ("true or false", lambda v: isinstance(v, bool)),
    "params": ("an object", lambda v: isinstance(v, dict)), "collection": ("an object", lambda v: isinstance(v, dict)),
    "files": ("an object {file name: {...}}", lambda v: isinstance(v, dict) and all(isinstance(x, dict)
                                                                                    for x in v.values())),
}
_FILE_TYPES: dict[str, tuple[str, Any]] = {  # the fields of each entry of ``files``
    "transitions": ("an integer >= 0", _count), "episodes": ("an integer >= 0", _count),
    "sha256": ("64 lowercase hex digits", lambda v: isinstance(v, str) and bool(_SHA_RE.match(v))),
    "episode_returns": ("a list of finite numbers", _finite_list), "eps": ("a list of finite numbers", _finite_list),
    "episode_success": ("a list of true/false/null", lambda v: isinstance(v, list) and all(
        x is None or isinstance(x, (bool, int, float)) and np.isfinite(x) for x in v)),
}
_ANCHORS = (("random_score", "demonstrator_score"), ("random_score", "expert_score"),
            ("reference_random_score", "reference_expert_score"))


def _nonfinite(v: Any, path: str) -> str | None:
    """The path of the first NaN/inf number anywhere in a JSON value (json reads NaN and Infinity)."""
    if isinstance(v, float) and not np.isfinite(v):
        return path
    items = v.items() if isinstance(v, dict) else enumerate(v) if isinstance(v, list) else ()
    for k, x in items:
        bad = _nonfinite(x, f"{path}.{k}" if isinstance(k, str) else f"{path}[{k}]")
        if bad:
            return bad
    return None


def check_metadata_types(meta: dict[str, Any], where: str | Path) -> None:
    """Known fields have the type and range readers rely on, no number is NaN/inf and the score anchors differ
    (normalised scores divide by their difference): a DatasetError naming the field, not a TypeError in training."""
    for k, (what, ok) in _META_TYPES.items():
        if meta.get(k) is not None and not ok(meta[k]):
            raise DatasetError(f"{where}: metadata field {k!r} must be {what}, got {json.dumps(meta[k])[:80]}")
    for k, v in meta.items():
        bad = _nonfinite(v, k)
        if bad:
            raise DatasetError(f"{where}: metadata field {bad!r} is {v if bad == k else 'NaN/inf'}, expected a "
                               f"finite number")
    for lo, hi in _ANCHORS:
        if meta.get(lo) is not None and meta.get(hi) is not None and meta[lo] == meta[hi]:
            raise DatasetError(f"{where}: metadata fields {lo!r} and {hi!r} are both {meta[lo]}; normalised "
                               f"scores divide by their difference, so they must differ")
    for name, info in (meta.get("files") or {}).items():
        if Path(name).name != name or not name.endswith(".h5"):  # JSON keys are strings
            raise DatasetError(f"{where}: metadata field 'files' lists {name!r}, expected a file name ending "
                               f"in .h5 (no folders)")
        for k, (what, ok) in _FILE_TYPES.items():
            if info.get(k) is not None and not ok(info[k]):
                raise DatasetError(f"{where}: metadata field 'files.{name}.{k}' must be {what}, got "
                                   f"{json.dumps(info[k])[:80]}")


def check_listed_files(task_dir: str | Path, meta: dict[str, Any], files: Iterable[Path]) -> None:
    """Where the metadata lists its histories (``flowdpt collect``'s, which has ``collection``, must; the authors'
    has no ``files``), the directory holds exactly those: a missing or extra one is an error, not another dataset."""
    listed = meta.get("files")
    where = metadata_path(task_dir)
    if listed is None:
        if meta.get("collection") is not None:
            raise DatasetError(f"{where}: metadata field 'files' is missing; a collected task lists its histories")
        return
    have = {p.name for p in files}
    missing, extra = sorted(set(listed) - have), sorted(have - set(listed))
    if missing:
        raise DatasetError(f"{Path(task_dir) / missing[0]}: listed in the task metadata but missing")
    if extra:
        raise DatasetError(f"{Path(task_dir) / extra[0]}: a history file that metadata field 'files' of "
                           f"{where.name} does not list")


def find_task_dirs(root: str | Path) -> Iterator[Path]:
    """Every directory under ``root`` that holds ``.h5`` files or its own ``<dirname>.json``."""
    root = Path(root)
    yield from sorted({p.parent for p in root.rglob("*.h5")} | {p.parent for p in root.rglob("*.json")
                                                               if p.stem == p.parent.name})


def history_files(task_dir: str | Path) -> list[Path]:
    return sorted(Path(task_dir).glob("*.h5"))


def task_complete(tdir: str | Path, name: str | None = None) -> bool:
    """Its JSON says complete and it holds exactly the histories listed, of their length and checksum. ``name``:
    the task folder's name where ``tdir`` is a temp folder (the JSON is ``<name>.json``)."""
    tdir = Path(tdir)
    p = tdir / f"{name}.json" if name else metadata_path(tdir)
    try:
        meta = json.loads(p.read_text())
        if not meta.get("complete"):
            return False
        for fname, info in meta["files"].items():
            with h5py.File(tdir / fname, "r") as f:
                if read_layout(f).length != info["transitions"]:
                    return False
            if info.get("sha256") and file_sha256(tdir / fname) != info["sha256"]:
                return False  # damaged since: collected again
        return set(meta["files"]) == {f.name for f in history_files(tdir)}
    except Exception:
        return False
