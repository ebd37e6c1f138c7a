"""Checkpoints: a directory with model.safetensors, config.json, metadata.json and training_state.pt.

Written into ``<name>.tmp`` and renamed, so a crash never leaves a half checkpoint under the real name;
``latest`` is a small file naming the newest complete one.
"""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

from ..errors import FlowDPTError
from ..model import ModelConfig, build_model

MODEL_FILE, CONFIG_FILE, META_FILE, STATE_FILE = "model.safetensors", "config.json", "metadata.json", \
    "training_state.pt"


def save_checkpoint(path: str | Path, model: torch.nn.Module, config: dict[str, Any], metadata: dict[str, Any],
                    state: dict[str, Any] | None = None) -> Path:
    """Write into ``path``.tmp, then rename: a save that fails half-way (a crash, a full disk) never touches
    the checkpoints already there, and its temp dir is removed or, after a crash, ignored and replaced."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir(parents=True)
        sd = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
        save_file(sd, tmp / MODEL_FILE, metadata={"format": "flowdpt", "model_type": "FMDPT"})
        (tmp / CONFIG_FILE).write_text(json.dumps({**config, "model_type": "FMDPT"}, indent=2))
        (tmp / META_FILE).write_text(json.dumps(metadata, indent=1))
        if state is not None:
            torch.save(state, tmp / STATE_FILE)
    except (OSError, RuntimeError) as e:  # torch.save reports a failed write as a RuntimeError
        shutil.rmtree(tmp, ignore_errors=True)
        try:
            kept = f"the last complete checkpoint, {resolve_checkpoint(path.parent).name}, is intact"
        except FlowDPTError:
            kept = "there is no earlier checkpoint"
        raise FlowDPTError(f"could not write checkpoint {path.name} ({e}); nothing of it was kept and {kept}; "
                           f"free space and rerun with --resume") from None
    if path.exists():
        shutil.rmtree(path)
    os.replace(tmp, path)
    latest = path.parent / "latest"
    latest_tmp = path.parent / "latest.tmp"
    latest_tmp.write_text(path.name)
    os.replace(latest_tmp, latest)
    return path


def resolve_checkpoint(path: str | Path) -> Path:
    """A checkpoint dir, or a run dir / checkpoints dir whose ``latest`` names one."""
    path = Path(path)
    for cand in (path, path / "checkpoints"):
        if (cand / MODEL_FILE).exists():
            return cand
        if (cand / "latest").exists():
            ck = cand / (cand / "latest").read_text().strip()
            if (ck / MODEL_FILE).exists():
                return ck
        # no (valid) ``latest``, e.g. a crash between replacing a checkpoint and updating it: the newest
        # complete step-* directory (``.tmp`` ones are unfinished writes, never picked)
        done = sorted(p for p in cand.glob("step-*") if p.is_dir() and not p.name.endswith(".tmp")
                      and all((p / f).exists() for f in (MODEL_FILE, CONFIG_FILE, META_FILE)))
        if done:
            return done[-1]
    raise FlowDPTError(f"{path}: no checkpoint found (expected {MODEL_FILE} there, or a run directory with "
                       f"checkpoints/latest)")


def read_checkpoint_info(path: str | Path) -> tuple[dict, dict, Path]:
    """(config, metadata, dir) without loading the weights: enough to plan an evaluation."""
    ck = resolve_checkpoint(path)
    return json.loads((ck / CONFIG_FILE).read_text()), json.loads((ck / META_FILE).read_text()), ck


def load_checkpoint(path: str | Path, device: str | torch.device = "cpu") -> tuple[torch.nn.Module, dict, dict, Path]:
    """Rebuild the model from config.json and load the weights. Returns (model, config, metadata, dir)."""
    ck = resolve_checkpoint(path)
    config = json.loads((ck / CONFIG_FILE).read_text())
    metadata = json.loads((ck / META_FILE).read_text())
    mcfg = ModelConfig.from_dict(config["model"])
    model = build_model(mcfg)
    sd = load_file(ck / MODEL_FILE, device=str(device))
    missing, unexpected = model.load_state_dict(sd, strict=False)
    if missing or unexpected:
        raise FlowDPTError(f"{ck}: weights do not match the config (missing {missing[:5]}, unexpected "
                           f"{unexpected[:5]})")
    return model.to(device), config, metadata, ck


def load_training_state(path: str | Path, device: str | torch.device = "cpu") -> dict[str, Any]:
    """The optimizer/scheduler/RNG state of a checkpoint, loaded with ``weights_only=True``: a file holding
    anything but tensors and plain containers (e.g. a pickle that would run code) is refused, not executed."""
    try:
        return torch.load(path, map_location=device, weights_only=True)
    except Exception as e:  # torch raises UnpicklingError (or RuntimeError for a torn file)
        why = str(e).strip().splitlines()[0][:200] if str(e).strip() else type(e).__name__
        raise FlowDPTError(f"{path}: not a training state this version can load safely ({why}); it is "
                           f"refused rather than unpickled. Delete the checkpoint to start from the previous "
                           f"one, or train from scratch") from None


def prune_checkpoints(ckdir: Path, keep: int) -> None:
    steps = sorted(p for p in ckdir.glob("step-*") if p.is_dir() and not p.name.endswith(".tmp"))
    for p in steps[:-keep] if keep > 0 else []:
        shutil.rmtree(p, ignore_errors=True)
