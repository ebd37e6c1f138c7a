"""Convert checkpoints between the authors' release (``model.pth``, ``config.json``, ``metadata.json``;
REFERENCE.md §2.5, §8) and flowdpt's (``model.safetensors``, ``config.json``, ``metadata.json``). The two are
the same network (REFERENCE.md §1.5, §8), so only group segments are renamed: ``<prefix>.<their group>.<rest>``
<-> ``<prefix>.<module_key(our group)>.<rest>``. Their two leftover V1 tensors (``UNUSED_KEYS``) are kept in
``authors_unused.safetensors`` so that converting back gives their file bit for bit. Every check fails with
one FlowDPTError naming the file and the key or field; a pickle holding anything but tensors is refused by
``torch.load(weights_only=True)``, never executed."""
from __future__ import annotations

import json
import re
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

from ..atomic import atomic_path, atomic_write, refuse_symlink
from ..errors import FlowDPTError, describe
from ..model import ModelConfig
from ..model.flowdpt import FlowDPT, module_key

AUTHORS_MODEL, AUTHORS_CONFIG, AUTHORS_META = "model.pth", "config.json", "metadata.json"
_LAYOUT = f"the authors' checkpoint directory holds {AUTHORS_MODEL}, {AUTHORS_CONFIG} and {AUTHORS_META}"
UNUSED_FILE = "authors_unused.safetensors"
UNUSED_KEYS = ("encoder.prev_acs_padding", "encoder.prev_rew_padding")
# state-dict keys with a group segment: <prefix>.<group>.<rest>; ModuleDict keys never hold a '.'
_GROUPED = re.compile(r"^(encoder\.obs_encoders|encoder\.acs_encoders|encoder\.rews_encoders|head\.acs_decoders)"
                      r"\.([^.]+)\.(.+)$")
# their config field -> ours (REFERENCE.md §1.2)
_CONFIG_FIELDS = {"transformer_depth": "n_layers", "transformer_heads": "n_heads", "hidden_dim": "d_model",
                  "intermediate_size": "d_ff", "observation_emb_dim": "obs_emb", "action_emb_dim": "act_emb",
                  "reward_emb_dim": "rew_emb", "normalize_qk": "qk_norm", "bias": "bias"}
_THEIRS = {o: t for t, o in _CONFIG_FIELDS.items()}
# settings our model has no option for: (field, the only value it supports)
_FIXED = (("add_bos", True), ("norm_obs", True), ("norm_acs", False), ("parallel_residual", False),
          ("shared_attention_norm", False), ("norm_class", "LayerNorm"), ("mlp_class", "GptNeoxMLP"),
          ("model_type", "FMDPT"))
# the authors' inference feeds at most context_len - 3 transitions and trains on context_len - 1 (§1.7, §3.1);
# ours counts context transitions, so their context_len - 1 (what the model was trained on) is ours
CONTEXT_OFFSET = 1


@dataclass
class ConversionReport:
    """What a conversion did: the names it mapped, the tensors it could not place, and notes."""
    out: Path
    tasks: dict[str, str] = field(default_factory=dict)    # their task name -> ours
    groups: dict[str, str] = field(default_factory=dict)   # their group name -> ours
    unused: list[str] = field(default_factory=list)        # their keys our model has no place for
    notes: list[str] = field(default_factory=list)

    def lines(self) -> list[str]:
        renamed = {a: b for a, b in self.tasks.items() if a != b}
        out = [f"wrote {self.out}: {len(self.tasks)} task(s), {len(self.groups)} group(s)"]
        out += [f"  group {a!r} -> {b!r}" for a, b in self.groups.items() if a != b]
        out += [f"  task {a!r} -> {b!r}" for a, b in sorted(renamed.items())[:20]]
        if len(renamed) > 20:
            out.append(f"  ... and {len(renamed) - 20} more renamed tasks")
        out += [f"  unused by flowdpt's model (kept in {UNUSED_FILE}): {k}" for k in self.unused]
        out += [f"  note: {n}" for n in self.notes]
        return out


def load_authors_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """Their ``model.pth`` as a flat {name: tensor} dict. ``weights_only=True``: a pickle that would build
    any other object (or run code) is refused; a file that holds more than a state dict is an error."""
    path = Path(path)
    if not path.is_file():
        raise FlowDPTError(f"{path}: missing ({_LAYOUT})")
    from ..training.checkpoint import require_safe_torch
    require_safe_torch(path)
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True, mmap=zipfile.is_zipfile(path))
    except Exception as e:  # UnpicklingError for a refused global, RuntimeError/EOFError for a torn file
        raise FlowDPTError(f"{path}: not a state dict that can be loaded safely ({describe(e, 160)}); "
                           f"it was refused, not unpickled") from None
    if not isinstance(obj, Mapping):
        raise FlowDPTError(f"{path}: holds a {type(obj).__name__}, not a state dict (a mapping of names to tensors)")
    bad = [k for k, v in obj.items() if not isinstance(k, str) or not isinstance(v, torch.Tensor)]
    if bad:
        inner = [k for k in ("state_dict", "model", "model_state") if isinstance(obj.get(k), Mapping)]
        hint = f"; it looks like a training checkpoint: save its {inner[0]!r} entry alone" if inner else ""
        raise FlowDPTError(f"{path}: not a plain state dict: entry {str(bad[0])!r} is a "
                           f"{type(obj[bad[0]]).__name__}, not a tensor{hint}")
    return dict(obj)


def _read_json(path: Path) -> Any:
    if not path.is_file():
        raise FlowDPTError(f"{path}: missing ({_LAYOUT})")
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise FlowDPTError(f"{path}: not a readable JSON file ({type(e).__name__}: {str(e)[:120]})") from None


def _model_config(cfg: Any, where: Path) -> dict[str, Any]:
    """Our model's fields from their config.json, ``asdict(TrainConfig)``: flat or with nested sections
    (pyrallis); fields are looked up at the top level first, then one level down."""
    if not isinstance(cfg, dict):
        raise FlowDPTError(f"{where}: expected a JSON object")
    flat = {k: x for v in cfg.values() if isinstance(v, dict) for k, x in v.items()}
    flat.update({k: v for k, v in cfg.items() if not isinstance(v, dict)})
    out = {}
    for theirs, ours in _CONFIG_FIELDS.items():
        if theirs not in flat:
            raise FlowDPTError(f"{where}: no field {theirs!r} (the authors' config.json names the model's "
                               f"sizes: {', '.join(_CONFIG_FIELDS)})")
        out[ours] = flat[theirs]
    for k in ("n_layers", "n_heads", "d_model", "d_ff", "obs_emb", "act_emb", "rew_emb"):
        if not isinstance(out[k], int) or isinstance(out[k], bool) or out[k] < 1:
            raise FlowDPTError(f"{where}: {_THEIRS[k]} must be a positive integer, got {out[k]!r}")
    for k, want in _FIXED:
        if k in flat and flat[k] != want:
            raise FlowDPTError(f"{where}: {k} = {flat[k]!r}; flowdpt's model implements only {k} = {want!r} "
                               f"(the published Vintix II setting), so these weights cannot be converted")
    ctx = flat.get("context_len", 4096)
    if not isinstance(ctx, int) or ctx <= CONTEXT_OFFSET:
        raise FlowDPTError(f"{where}: context_len must be an integer > {CONTEXT_OFFSET}, got {ctx!r}")
    out["context_len"] = ctx - CONTEXT_OFFSET
    return out


def _check_config_against_weights(mc: dict[str, Any], sd: dict[str, torch.Tensor], where: Path, pth: Path) -> None:
    """A config.json that describes another model than model.pth holds: one error naming the field and the
    tensor that contradicts it (before any key-by-key comparison, which would only list symptoms)."""
    def bad(field_: str, what: str) -> FlowDPTError:
        return FlowDPTError(f"{where}: {_THEIRS[field_]} = {mc[field_]} does not match the weights: {what}")

    def shape(key: str) -> str:
        return f"{pth.name} has {key!r} of shape {tuple(sd[key].shape)}"

    def has(key: str) -> str:
        return f"{pth.name} {'has' if key in sd else 'has no'} {key!r}"
    if "encoder.bos" in sd and sd["encoder.bos"].shape[-1] != mc["d_model"]:
        raise bad("d_model", shape("encoder.bos"))
    fc = "transformer.blocks.0.mlp.fc.weight"
    if fc in sd and sd[fc].shape[0] != mc["d_ff"]:
        raise bad("d_ff", shape(fc))
    for k, v in sd.items():
        m = _GROUPED.match(k)
        if m and m.group(3) == "layers.0.weight":
            f_ = {"encoder.obs_encoders": "obs_emb", "encoder.acs_encoders": "act_emb",
                  "encoder.rews_encoders": "rew_emb"}[m.group(1)]
            if v.shape[0] != mc[f_]:
                raise bad(f_, shape(k))
    blocks = {int(k.split(".")[2]) for k in sd if k.startswith("transformer.blocks.") and k.endswith(".norm1.weight")}
    if blocks and (max(blocks) + 1 != mc["n_layers"]):
        k = f"transformer.blocks.{max(blocks)}.norm1.weight"
        raise bad("n_layers", f"{pth.name} has blocks 0..{max(blocks)} ({k!r})")
    qn = "transformer.blocks.0.attention.q_norm.weight"
    if (qn in sd) != bool(mc["qk_norm"]):
        raise bad("qk_norm", has(qn))
    if qn in sd and sd[qn].shape[0] * mc["n_heads"] != mc["d_model"]:
        raise bad("n_heads", f"{qn!r} has shape {tuple(sd[qn].shape)} (head dim x heads must be hidden_dim "
                             f"{mc['d_model']})")
    ib = "transformer.blocks.0.attention.in_proj.bias"
    if (ib in sd) != bool(mc["bias"]) and "transformer.blocks.0.attention.in_proj.weight" in sd:
        raise bad("bias", has(ib))


def _task_dims(meta: Any, where: Path) -> dict[str, tuple[str, int, int]]:
    """task -> (their group, obs_dim, act_dim), checked: one width per group."""
    if not isinstance(meta, dict) or not meta:
        raise FlowDPTError(f"{where}: expected a non-empty object {{task name: {{metadata}}}}")
    out, first = {}, {}
    for t, m in meta.items():
        try:
            g, o, a = m["group_name"], int(m["observation_shape"]["proprio"][0]), int(m["action_dim"])
        except (KeyError, TypeError, IndexError, ValueError):
            raise FlowDPTError(f"{where}: task {t!r} needs group_name, observation_shape.proprio and "
                               f"action_dim") from None
        if m.get("action_type", "continuous") != "continuous":
            raise FlowDPTError(f"{where}: task {t!r}: action_type {m['action_type']!r}; only continuous is supported")
        if first.setdefault(g, (t, o, a))[1:] != (o, a):
            raise FlowDPTError(f"{where}: group {g!r} has tasks of different widths: {first[g][0]!r} "
                               f"{first[g][1:]}, {t!r} {(o, a)}")
        out[t] = (g, o, a)
    return out


def _catalog_names(dims: dict[str, tuple[str, int, int]], notes: list[str]):
    """Their task names onto catalog names (their bare and v2 Meta-World names are aliases), their groups onto the
    catalog group all their tasks map onto, of the same widths and claimed by no other; the rest keep their names."""
    from ..data.catalog import catalog_task
    cat, claims = {}, {}
    for t, (g, o, a) in dims.items():
        c = catalog_task(t)
        if c is not None and (c.obs_dim, c.action_dim) != (o, a) and c.obs_dim is not None:
            notes.append(f"task {t!r}: the catalog's {c.name} is ({c.obs_dim}, {c.action_dim})-dimensional, the "
                         f"checkpoint's ({o}, {a}); kept under the authors' name")
            c = None
        cat[t] = c
        claims.setdefault(g, set()).add(c.group if c is not None else None)
    groups = {g: next(iter(cs)) if len(cs) == 1 and None not in cs else g for g, cs in claims.items()}
    # injective after module_key: a clash keeps the authors' names for the groups involved
    keys: dict[str, list[str]] = {}
    for g, ours in groups.items():
        keys.setdefault(module_key(ours), []).append(g)
    for g in [g for gs in keys.values() if len(gs) > 1 for g in gs]:
        if groups[g] != g:
            notes.append(f"group {g!r}: catalog group {groups[g]!r} is shared with another of the authors' "
                         f"groups; kept under the authors' name")
        groups[g] = g
    seen = {}
    for g, ours in groups.items():
        if seen.setdefault(module_key(ours), g) != g:
            raise FlowDPTError(f"groups {seen[module_key(ours)]!r} and {g!r} map onto the same module name "
                               f"{module_key(ours)!r} ('.' becomes '_'); rename one in {AUTHORS_META}")
    tasks: dict[str, str] = {}
    for t, (g, _, _) in dims.items():
        c = cat[t]
        name = c.name if c is not None and groups[g] == c.group and c.name not in tasks.values() else t
        if name in tasks.values():
            raise FlowDPTError(f"tasks map onto the same name {name!r}; rename one in {AUTHORS_META}")
        tasks[t] = name
    return tasks, groups, cat


def _segment_of(group: str, present: set[str]) -> str:
    """The state-dict segment of one of their groups: the name itself (their ModuleDict key), or, for a
    name holding a character a ModuleDict forbids, its module_key."""
    return group if group in present or module_key(group) not in present else module_key(group)


def refuse_foreign_dir(out: Path, ignore: tuple[str, ...] = ()) -> None:
    """The output of a conversion replaces ``out`` as a whole: refuse one that holds anything (or is not a
    folder, or is a link) rather than delete a folder this conversion did not create."""
    refuse_symlink(out)
    if out.exists() and (not out.is_dir() or any(p.name not in ignore for p in out.iterdir())):
        raise FlowDPTError(f"{out}: already exists and is not an empty folder; convert writes a new folder, "
                           f"so remove it or choose another --out")


def from_authors(src: str | Path, out: str | Path) -> ConversionReport:
    """Convert the authors' checkpoint directory ``src`` into a flowdpt checkpoint at ``out``, holding
    ``out``'s lock (its lock file alone does not make ``out`` a used folder)."""
    from ..locks import LOCK_FILE, exclusive
    out = Path(out)
    refuse_foreign_dir(out, ignore=(LOCK_FILE,))  # before the lock, which would make the folder
    created = not out.exists()
    try:
        with exclusive(out, "flowdpt convert from-authors"):
            return _from_authors(Path(src), out)
    except BaseException:
        if created and out.is_dir() and not any(out.iterdir()):
            out.rmdir()  # the lock's folder: a failed conversion leaves nothing behind
        raise


def _from_authors(src: Path, out: Path) -> ConversionReport:
    from ..data.catalog import pooled_stats
    from ..locks import LOCK_FILE
    from ..training.checkpoint import save_checkpoint
    refuse_foreign_dir(out, ignore=(LOCK_FILE,))
    pth, cpath, mpath = src / AUTHORS_MODEL, src / AUTHORS_CONFIG, src / AUTHORS_META
    raw_cfg, meta = _read_json(cpath), _read_json(mpath)
    sd = load_authors_state_dict(pth)
    mc = _model_config(raw_cfg, cpath)
    _check_config_against_weights(mc, sd, cpath, pth)
    dims = _task_dims(meta, mpath)
    notes: list[str] = []
    task_map, group_map, cat = _catalog_names(dims, notes)
    gdims = {g: (o, a) for g, o, a in dims.values()}
    try:
        cfg = ModelConfig(**mc, groups={group_map[g]: [o, a] for g, (o, a) in gdims.items()})
    except ValueError as e:
        raise FlowDPTError(f"{cpath}: {e}") from None
    with torch.device("meta"):  # shapes only: the tensors come from model.pth
        model = FlowDPT(cfg)
    want = model.state_dict()

    # their key -> ours
    present = {m.group(2) for k in sd if (m := _GROUPED.match(k))}
    seg2group = {_segment_of(g, present): g for g in gdims}
    mapped: dict[str, torch.Tensor] = {}
    unused = {k: sd[k] for k in UNUSED_KEYS if k in sd}
    for k, v in sd.items():
        if k in unused:
            continue
        m, ours = _GROUPED.match(k), k
        if m:
            g = seg2group.get(m.group(2))
            if g is None:
                raise FlowDPTError(f"{pth}: unknown key {k!r}: group {m.group(2)!r} is not a group_name in "
                                   f"{AUTHORS_META} ({', '.join(sorted(gdims))})")
            ours = f"{m.group(1)}.{module_key(group_map[g])}.{m.group(3)}"
        if ours not in want:
            raise FlowDPTError(f"{pth}: unknown key {k!r} (no tensor of that name in the model that "
                               f"{AUTHORS_CONFIG} describes)")
        if tuple(v.shape) != tuple(want[ours].shape):
            raise FlowDPTError(f"{pth}: key {k!r} has shape {tuple(v.shape)}, the model of {AUTHORS_CONFIG} and "
                               f"{AUTHORS_META} expects {tuple(want[ours].shape)}")
        if not v.is_floating_point():
            raise FlowDPTError(f"{pth}: key {k!r} is {v.dtype}, expected floating point")
        if v.dtype != torch.float32:
            notes.append(f"{k}: {v.dtype} converted to float32")
        mapped[ours] = v.to(torch.float32)
    segments = {group_map[g]: _segment_of(g, present) for g in gdims}
    key2seg = {module_key(ours): seg for ours, seg in segments.items()}  # one-to-one: _catalog_names checks it
    back = sorted(f"{m.group(1)}.{key2seg[m.group(2)]}.{m.group(3)}" if (m := _GROUPED.match(k)) else k
                  for k in want if k not in mapped)
    if back:
        more = f" (and {len(back) - 1} more)" if len(back) > 1 else ""
        raise FlowDPTError(f"{pth}: missing key {back[0]!r}{more}")
    notes += [f"{k}: not in {AUTHORS_MODEL} (nothing to keep)" for k in UNUSED_KEYS if k not in sd]

    # metadata: their fields under our names; scores from theirs or from the catalog's copy of their table
    metadata = {}
    for t, m in meta.items():
        g, o, a = dims[t]
        c = cat[t]
        ref = (c.reference or {}) if c is not None else {}
        mm = json.loads(json.dumps(m))
        mm["authors_fields"] = sorted(m)
        mm["authors_task_name"], mm["authors_group_name"] = t, g
        mean, std = m.get("obs_mean"), m.get("obs_std")
        if mean is None or std is None:
            members = [x for x in meta.values() if x["group_name"] == g and x.get("obs_mean") is not None
                       and x.get("obs_std") is not None]
            if not members:
                raise FlowDPTError(f"{mpath}: task {t!r} has no obs_mean/obs_std and neither has any task of its "
                                   f"group {g!r} (norm_obs needs them)")
            mean, std = (x.tolist() for x in pooled_stats([1] * len(members), [x["obs_mean"] for x in members],
                                                          [x["obs_std"] for x in members]))
            notes.append(f"task {t!r}: no obs_mean/obs_std; using the mean of its group's tasks'")
        for name, v in (("obs_mean", mean), ("obs_std", std)):
            arr = np.asarray(v, dtype=np.float64)
            if arr.shape != (o,) or not np.all(np.isfinite(arr)):
                raise FlowDPTError(f"{mpath}: task {t!r}: {name} must be {o} finite numbers, got shape {arr.shape}")
        split = m.get("split") or {"default": "train", "test": "test"}.get(m.get("type")) or \
            (c.split if c is not None else None) or ref.get("split") or "train"
        rscale = m.get("reward_scale", c.reward_scale if c is not None else None)
        mm.update({"group_name": group_map[g], "observation_shape": {"proprio": [o]}, "action_dim": a,
                   "action_type": "continuous", "obs_mean": mean, "obs_std": std,
                   "reward_scale": float(rscale if rscale is not None else 1.0), "split": split,
                   "domain": m.get("domain") or (c.domain if c is not None else "authors"),
                   "random_score": m.get("random_score", ref.get("random_score")),
                   "demonstrator_score": m.get("demonstrator_score", m.get("expert_score", ref.get("expert_score"))),
                   "obs_norm": "task"})
        if rscale is None:
            notes.append(f"task {t!r}: no reward_scale in {AUTHORS_META} or the catalog; using 1")
        metadata[task_map[t]] = mm

    model.load_state_dict(mapped, assign=True)  # the loaded tensors themselves: no second copy
    config = {"model": cfg.to_dict(), "converted_from": {
        "format": "authors", "source": str(src), "config": raw_cfg, "groups": {group_map[g]: g for g in gdims},
        "tasks": {task_map[t]: t for t in meta}, "segments": segments}}
    # the extra tensors go into the same folder before its rename: a kill never leaves a checkpoint without them
    save_checkpoint(out, model, config, metadata, extra={UNUSED_FILE: unused} if unused else None, latest=False)
    return ConversionReport(out=out, tasks=task_map, groups=group_map, unused=sorted(unused), notes=notes)


def _authors_config(cfg: ModelConfig, base: dict[str, Any] | None) -> dict[str, Any]:
    """Their config.json: the original one where the checkpoint came from theirs (its sizes checked against
    ours), else a flat one with their field names and values (REFERENCE.md §1.2)."""
    sizes = {t: getattr(cfg, o) for t, o in _CONFIG_FIELDS.items()}
    sizes["context_len"] = cfg.context_len + CONTEXT_OFFSET
    if base is not None:
        out = json.loads(json.dumps(base))
        for sec in [out] + [v for v in out.values() if isinstance(v, dict)]:
            sec.update({k: sizes[k] for k in sec if k in sizes})
        return out
    return {**sizes, "attn_dropout": 0.0, "residual_dropout": 0.0, "parallel_residual": False,
            "shared_attention_norm": False, "norm_class": "LayerNorm", "mlp_class": "GptNeoxMLP",
            "inner_ep_pos_enc": False, "norm_obs": True, "norm_acs": False, "add_bos": True, "model_type": "FMDPT"}


def to_authors(ckpt: str | Path, out: str | Path) -> ConversionReport:
    """Write a flowdpt checkpoint as the authors' directory (``model.pth``, ``config.json``, ``metadata.json``)."""
    from safetensors.torch import load_file
    from ..training.checkpoint import load_checkpoint
    model, config, metadata, ck = load_checkpoint(ckpt, "cpu")
    cfg = model.cfg
    if cfg.layout != "paper" or cfg.head != "flow":
        raise FlowDPTError(f"{ck}: layout {cfg.layout!r} with a {cfg.head!r} head has no counterpart in the "
                           f"authors' model (only layout 'paper' with the flow head converts)")
    conv = config.get("converted_from") if isinstance(config.get("converted_from"), dict) else {}
    names, segs = conv.get("groups") or {}, conv.get("segments") or {}
    theirs = {g: names.get(g) or module_key(g) for g in cfg.groups}  # their ModuleDict needs a valid key
    seg = {g: segs.get(g) or module_key(theirs[g]) for g in cfg.groups}
    if len(set(seg.values())) != len(seg):
        raise FlowDPTError(f"{ck}: two groups would share one name in the authors' layout: {seg}")
    by_key = {module_key(g): g for g in cfg.groups}
    sd = {f"{m.group(1)}.{seg[by_key[m.group(2)]]}.{m.group(3)}" if (m := _GROUPED.match(k)) else k:
          v.detach().clone().contiguous() for k, v in model.state_dict().items()}
    report = ConversionReport(out=Path(out))
    extra = ck / UNUSED_FILE
    kept = load_file(extra) if extra.is_file() else {}
    for k, shape in zip(UNUSED_KEYS, ((1, cfg.act_emb), (1, cfg.rew_emb))):
        sd[k] = kept[k] if k in kept else torch.zeros(shape)
        if k not in kept:
            report.notes.append(f"{k}: not in the checkpoint, written as zeros (the authors' DPT never reads it)")
    tnames = conv.get("tasks") or {}
    meta = {}
    for t, m in metadata.items():
        name = m.get("authors_task_name") or tnames.get(t) or t
        keep = m.get("authors_fields")
        mm = {k: v for k, v in m.items() if (k in keep if keep is not None else
                                             k not in ("authors_fields", "authors_task_name", "authors_group_name"))}
        mm.update(group_name=theirs[m["group_name"]],
                  **{k: m[k] for k in ("observation_shape", "action_dim", "obs_mean", "obs_std", "reward_scale")})
        mm.setdefault("action_type", "continuous")
        if name in meta:
            raise FlowDPTError(f"{ck}: tasks {t!r} and another map onto the authors' name {name!r}")
        meta[name] = mm
        report.tasks[name] = t
    report.groups = {theirs[g]: g for g in cfg.groups}
    from ..locks import exclusive
    out = Path(out)
    with exclusive(out, "flowdpt convert to-authors"):
        with atomic_path(out / AUTHORS_MODEL) as tmp:
            torch.save(sd, tmp)
        atomic_write(out / AUTHORS_CONFIG, json.dumps(_authors_config(cfg, conv.get("config")), indent=2))
        atomic_write(out / AUTHORS_META, json.dumps(meta, indent=1))
    return report
