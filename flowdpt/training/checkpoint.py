"""Checkpoints: a directory with model.safetensors, config.json, metadata.json and training_state.pt, written into
a temp folder, fsynced and renamed, so a crash never leaves a half checkpoint under the real name; ``latest`` names
the newest complete one. config.json records the SHA-256 of the other files and of its own settings; every reader
checks them and what it loads: a damaged checkpoint is one error naming the file, never a model with wrong weights."""
from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from ..atomic import atomic_dir, atomic_write, fsync_dir, refuse_symlink
from ..data.format import file_sha256
from ..errors import FlowDPTError, describe, first_line
from ..model import ModelConfig, build_model

MODEL_FILE, CONFIG_FILE = "model.safetensors", "config.json"
META_FILE, STATE_FILE = "metadata.json", "training_state.pt"


def save_checkpoint(path: str | Path, model: torch.nn.Module, config: dict[str, Any], metadata: dict[str, Any],
                    state: dict[str, Any] | None = None, *, extra: dict[str, dict[str, torch.Tensor]] | None = None,
                    latest: bool = True) -> Path:
    """Save atomically; a failed save leaves the checkpoints already there untouched. ``extra``: more safetensors
    files (name -> tensors). ``latest``: point the parent's ``latest`` at it (not for a converted checkpoint)."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        for stale in [*path.parent.glob(f"{path.name}.tmp"), *path.parent.glob(f"{path.name}.*.tmp")]:  # killed saves
            if stale.is_dir() and not stale.is_symlink():
                shutil.rmtree(stale, ignore_errors=True)
        with atomic_dir(path) as tmp:
            sd = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
            save_file(sd, tmp / MODEL_FILE, metadata={"format": "flowdpt", "model_type": "FMDPT"})
            for name, tensors in (extra or {}).items():
                save_file({k: v.contiguous() for k, v in tensors.items()}, tmp / name)
            if state is not None:
                torch.save(state, tmp / STATE_FILE)
            (tmp / META_FILE).write_text(json.dumps(metadata, indent=1))
            write_config(tmp, {**config, "model_type": "FMDPT"})
    except (OSError, RuntimeError) as e:  # torch.save reports a failed write as a RuntimeError
        try:
            kept = f"the last complete checkpoint, {resolve_checkpoint(path.parent).name}, is intact"
        except FlowDPTError:
            kept = "there is no earlier checkpoint"
        raise FlowDPTError(f"could not write checkpoint {path.name} ({e}); nothing of it was kept and {kept}; "
                           f"free space and rerun with --resume") from None
    if latest:
        atomic_write(path.parent / "latest", path.name)
    return path


def resolve_checkpoint(path: str | Path) -> Path:
    """A checkpoint dir, or a run dir / checkpoints dir whose ``latest`` names one."""
    path = Path(path)
    for cand in (path, path / "checkpoints"):
        if (cand / MODEL_FILE).exists():
            return cand
        if os.path.lexists(cand / "latest"):
            ck = latest_child(cand)
            if (ck / MODEL_FILE).exists():
                return ck
        # no (valid) ``latest``, e.g. after a crash between replacing a checkpoint and updating it
        done = [p for p in _step_dirs(cand) if all((p / f).exists() for f in (MODEL_FILE, CONFIG_FILE, META_FILE))]
        if done:
            return done[-1]
    raise FlowDPTError(f"{path}: no checkpoint found (expected {MODEL_FILE} there, or a run directory with "
                       f"checkpoints/latest)")


def _step_dirs(ckdir: Path) -> list[Path]:
    """The ``step-*`` checkpoint folders in ``ckdir``, oldest first, but ``.tmp`` ones (unfinished writes)."""
    return sorted(p for p in ckdir.glob("step-*") if p.is_dir() and not p.is_symlink() and not p.name.endswith(".tmp"))


def latest_child(ckdir: Path) -> Path:
    """The folder ``ckdir/latest`` names, directly inside ``ckdir`` (a downloaded run's ``../..`` must not load)."""
    f = ckdir / "latest"
    if f.is_symlink() or not f.is_file():
        raise FlowDPTError(f"{f}: must be a regular file holding a checkpoint folder's name, not a symbolic link "
                           f"or a folder")
    try:
        name = f.read_bytes()[:256].decode().strip()
    except (OSError, UnicodeDecodeError) as e:
        raise FlowDPTError(f"{f}: not a readable checkpoint name ({describe(e)})") from None
    if not name or "/" in name or "\\" in name or "\0" in name or ".." in name or name == ".":
        raise FlowDPTError(f"{f}: names {name[:60]!r}, expected the name of a checkpoint folder directly inside "
                           f"{ckdir} (no '/', no '..')")
    ck = ckdir / name
    if ck.is_symlink() or (ck.exists() and not ck.is_dir()):
        raise FlowDPTError(f"{f}: names {name!r}, which is {'a symbolic link' if ck.is_symlink() else 'a file'}; "
                           f"expected a checkpoint folder directly inside {ckdir}")
    return ck  # a name that does not exist (yet) falls back to the newest complete step-* folder


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise FlowDPTError(f"{path}: not a readable JSON file ({describe(e)})") from None


def settings_sha256(config: dict[str, Any]) -> str:
    """SHA-256 of a config.json's settings (every key but ``checksums``), key order aside."""
    return hashlib.sha256(json.dumps({k: v for k, v in config.items() if k != "checksums"}, sort_keys=True)
                          .encode()).hexdigest()


def write_config(ck: Path, config: dict[str, Any]) -> None:
    """Write ``ck``/config.json: ``config``'s settings and the checksums of them and of the files in ``ck`` now."""
    settings = {k: v for k, v in config.items() if k != "checksums"}
    sums = {f: file_sha256(ck / f) for f in (MODEL_FILE, STATE_FILE, META_FILE) if (ck / f).exists()}
    sums[CONFIG_FILE] = settings_sha256(settings)
    (ck / CONFIG_FILE).write_text(json.dumps({**settings, "checksums": sums}, indent=2))


def verify_settings(ck: Path, config: Any) -> None:
    """config.json must carry the checksums of its settings, metadata.json and weights (none: refused as changed)."""
    where = ck / CONFIG_FILE
    sums = config.get("checksums") if isinstance(config, dict) else None
    need = (CONFIG_FILE, META_FILE, MODEL_FILE)
    lacks = [f for f in need if not (isinstance(sums, dict) and isinstance(sums.get(f), str))]
    if lacks:
        raise FlowDPTError(f"{where}: no checksums of {', '.join(lacks)} (expected in its 'checksums'); a "
                           f"checkpoint flowdpt writes has them, so this one was edited or predates them: save "
                           f"it again with this flowdpt (e.g. train --resume a step)")
    if settings_sha256(config) != sums[CONFIG_FILE]:
        raise FlowDPTError(f"{where}: its settings differ from the sha256 recorded with them (the file was "
                           f"changed after it was saved)")
    verify_file(ck, META_FILE, config)


def read_checkpoint_info(path: str | Path) -> tuple[dict, dict, Path]:
    """(config, metadata, dir) without loading the weights: enough to plan an evaluation."""
    ck = resolve_checkpoint(path)
    config = _read_json(ck / CONFIG_FILE)
    verify_settings(ck, config)
    metadata = _read_json(ck / META_FILE)
    model_cfg(config, ck / CONFIG_FILE)
    if not isinstance(metadata, dict) or not all(isinstance(m, dict) for m in metadata.values()):
        raise FlowDPTError(f"{ck / META_FILE}: expected an object {{task name: {{metadata}}}}")
    return config, metadata, ck


def model_cfg(config: Any, where: Path) -> ModelConfig:
    """The ModelConfig of a checkpoint's config.json, or an error naming the file."""
    if not isinstance(config, dict) or not isinstance(config.get("model"), dict):
        raise FlowDPTError(f"{where}: no 'model' section (an object of model settings)")
    g = config["model"].get("groups")
    if not isinstance(g, dict) or not g or not all(
            isinstance(v, list) and len(v) == 2 and all(isinstance(x, int) and x > 0 for x in v) for v in g.values()):
        raise FlowDPTError(f"{where}: model.groups must be a non-empty object {{group: [obs_dim, action_dim]}}, "
                           f"got {json.dumps(g)[:80]}")
    for k in ("n_layers", "n_heads", "d_model", "d_ff", "obs_emb", "act_emb", "context_len", "flow_steps"):
        v = config["model"].get(k, 1)
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise FlowDPTError(f"{where}: model.{k} must be a positive integer, got {json.dumps(v)[:40]}")
    try:
        return ModelConfig.from_dict(config["model"])
    except (TypeError, ValueError, ArithmeticError) as e:
        raise FlowDPTError(f"{where}: bad model settings ({describe(e)})") from None


def verify_file(ck: Path, name: str, config: dict[str, Any]) -> None:
    """Compare a checkpoint file with the SHA-256 config.json recorded for it (required: none is an error)."""
    want = config["checksums"].get(name) if isinstance(config.get("checksums"), dict) else None
    p = ck / name
    if not p.is_file():
        raise FlowDPTError(f"{p}: missing or not a regular file")
    if not isinstance(want, str):
        raise FlowDPTError(f"{ck / CONFIG_FILE}: no checksum of {name} (expected in its 'checksums'); refusing "
                           f"to load {p} unchecked")
    if file_sha256(p) != want:
        raise FlowDPTError(f"{p}: contents differ from the sha256 recorded in {CONFIG_FILE} (the file is "
                           f"corrupted or was changed after it was saved)")


def load_weights(ck: Path, model: torch.nn.Module, config: dict[str, Any], device: str | torch.device = "cpu") -> None:
    """Load ck/model.safetensors into ``model``, checked: checksum, exactly its tensors, shapes, dtypes, finite."""
    p = ck / MODEL_FILE
    verify_file(ck, MODEL_FILE, config)
    try:
        sd = load_file(p, device=str(device))
    except (SafetensorError, OSError, RuntimeError, ValueError) as e:
        raise FlowDPTError(f"{p}: not a readable safetensors file ({describe(e)})") from None
    want = model.state_dict()
    missing, unexpected = sorted(set(want) - set(sd)), sorted(set(sd) - set(want))
    if missing or unexpected:
        raise FlowDPTError(f"{p}: weights do not match {CONFIG_FILE} (missing {missing[:3]}, unexpected "
                           f"{unexpected[:3]})")
    for k, v in sd.items():
        if v.shape != want[k].shape or v.dtype != want[k].dtype:
            raise FlowDPTError(f"{p}: tensor {k!r} is {v.dtype} {tuple(v.shape)}, the model built from "
                               f"{CONFIG_FILE} expects {want[k].dtype} {tuple(want[k].shape)}")
        if v.is_floating_point() and not bool(torch.isfinite(v).all()):
            raise FlowDPTError(f"{p}: tensor {k!r} holds NaN/inf values")
    # a model built on the meta device takes the loaded tensors themselves; a real one copies them in
    model.load_state_dict(sd, assign=any(p.is_meta for p in model.parameters()))


def check_metadata(metadata: Any, mcfg: ModelConfig, where: Path) -> None:
    """Each task's metadata names a model group, with observation statistics of its width (Agent.reset's input):
    Agent.load checks it, so that a damaged file fails there, naming itself."""
    if not isinstance(metadata, dict) or not metadata:
        raise FlowDPTError(f"{where}: expected a non-empty object {{task name: {{metadata}}}}")
    for task, m in metadata.items():
        at = f"{where}: task {task!r}:"
        if not isinstance(m, dict):
            raise FlowDPTError(f"{at} metadata is not an object")
        g = m.get("group_name")
        if not isinstance(g, str) or g not in mcfg.groups:
            raise FlowDPTError(f"{at} group_name {g!r} is not a group of the model ({', '.join(sorted(mcfg.groups))})")
        obs_dim, act_dim = mcfg.groups[g]
        shape = m.get("observation_shape")
        if not isinstance(shape, dict) or shape.get("proprio") != [obs_dim]:
            raise FlowDPTError(f"{at} observation_shape must be {{'proprio': [{obs_dim}]}} (group {g!r}), got "
                               f"{shape!r}")
        if m.get("action_dim") != act_dim:
            raise FlowDPTError(f"{at} action_dim must be {act_dim} (group {g!r}), got {m.get('action_dim')!r}")
        for k in ("obs_mean", "obs_std"):
            v = m.get(k)
            ok = isinstance(v, list) and len(v) == obs_dim and all(
                isinstance(x, (int, float)) and not isinstance(x, bool) and np.isfinite(x) for x in v)
            if not ok or (k == "obs_std" and min(v) < 0):
                raise FlowDPTError(f"{at} {k} must be {obs_dim} finite numbers{' >= 0' if k == 'obs_std' else ''}, "
                                   f"got {json.dumps(v)[:60]}")
        for k in ("reward_scale", "random_score", "demonstrator_score"):
            v = m.get(k)
            if v is not None and (not isinstance(v, (int, float)) or isinstance(v, bool) or not np.isfinite(v)):
                raise FlowDPTError(f"{at} {k} must be a finite number, got {json.dumps(v)[:40]}")
        lo, hi = m.get("random_score"), m.get("demonstrator_score")
        if lo is not None and lo == hi:
            raise FlowDPTError(f"{at} random_score and demonstrator_score are both {lo}; normalised scores divide "
                               f"by their difference")


def build_checked(config: dict[str, Any], where: Path) -> torch.nn.Module:
    """The model a checkpoint's config describes; settings that cannot build one are an error naming it."""
    mcfg = model_cfg(config, where)
    try:
        return build_model(mcfg)
    except (TypeError, ValueError, KeyError, AttributeError, ZeroDivisionError, RuntimeError, AssertionError) as e:
        raise FlowDPTError(f"{where}: the model settings do not build a model ({describe(e)})") from None


def load_checkpoint(path: str | Path, device: str | torch.device = "cpu") -> tuple[torch.nn.Module, dict, dict, Path]:
    """Rebuild the model from config.json and load the weights. Returns (model, config, metadata, dir)."""
    config, metadata, ck = read_checkpoint_info(path)
    with torch.device("meta"):  # shapes only: the tensors loaded below become the parameters (no second copy)
        model = build_checked(config, ck / CONFIG_FILE)
    load_weights(ck, model, config, device)
    return model.to(device), config, metadata, ck


def require_safe_torch(path: str | Path) -> None:
    """Refuse a pickle file under torch < 2.6, whose weights_only load could run code (CVE-2025-32434)."""
    major, minor = (int("".join(c for c in x if c.isdigit()) or 0) for x in torch.__version__.split(".")[:2])
    if (major, minor) < (2, 6):
        raise FlowDPTError(f"{path}: loading it safely needs torch >= 2.6 (this is {torch.__version__}); "
                           f"upgrade torch")


def load_training_state(path: str | Path, device: str | torch.device = "cpu") -> dict[str, Any]:
    """A checkpoint's optimizer/scheduler/RNG state, loaded ``weights_only``: a pickle that runs code is refused."""
    require_safe_torch(path)
    try:
        return torch.load(path, map_location=device, weights_only=True)
    except Exception as e:  # torch raises UnpicklingError (or RuntimeError for a torn file)
        raise FlowDPTError(f"{path}: not a training state this version can load safely ({first_line(e)}); it is "
                           f"refused rather than unpickled. Delete the checkpoint to start from the previous "
                           f"one, or train from scratch") from None


def prune_checkpoints(ckdir: Path, keep: int) -> None:
    """Keep the ``keep`` newest checkpoints; remove what killed saves left (the caller holds the run's lock)."""
    for p in _step_dirs(ckdir)[:-keep] if keep > 0 else []:
        shutil.rmtree(p, ignore_errors=True)
    for p in ckdir.glob("step-*.tmp"):
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
    for p in ckdir.glob(".latest.*.partial"):
        p.unlink(missing_ok=True)


RUN_FILES = ("checkpoints", "train_config.json", "metrics.jsonl")


def claim_run_dir(out: Path, resume: bool, fresh: bool = False) -> None:
    """Refuse to train into a folder holding another run unless told to continue it (``resume``) or replace it
    (``fresh``: its files are removed first): mixed runs make pruning keep the old run's higher steps."""
    out = Path(out)
    if resume and fresh:
        raise FlowDPTError(f"{out}: resume and fresh contradict each other; give one of them")
    used = [n for n in RUN_FILES + ("tb",) if os.path.lexists(out / n)]
    if resume or not [n for n in used if n in RUN_FILES]:
        return
    if not fresh:
        raise FlowDPTError(f"{out}: already holds a training run ({', '.join(used)}); pass --resume to continue "
                           f"it, --fresh to replace it, or choose another output folder")
    for n in used:
        p = out / n
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()
    fsync_dir(out)


def trim_metrics(path: Path, step: int) -> None:
    """Drop ``metrics.jsonl``'s rows past ``step`` (a killed run's, logged again on resume) and torn ones."""
    path = Path(path)
    if not os.path.lexists(path):
        return
    refuse_symlink(path)
    lines = path.read_bytes().splitlines(keepends=True)
    keep = []
    for ln in lines:
        try:
            row = json.loads(ln)
        except ValueError:
            continue
        if isinstance(row, dict) and isinstance(row.get("step"), int) and row["step"] <= step:
            keep.append(ln if ln.endswith(b"\n") else ln + b"\n")
    if keep != lines:
        atomic_write(path, b"".join(keep))
