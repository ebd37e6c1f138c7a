"""Model commands: ``model summary`` and ``train``."""
from __future__ import annotations

import argparse


def add(sub: argparse._SubParsersAction) -> None:
    m = sub.add_parser("model", help="model tools").add_subparsers(dest="sub", required=True)
    ms = m.add_parser("summary", help="parameter count of a preset or checkpoint")
    ms.add_argument("--preset", default="paper")
    ms.add_argument("--checkpoint")
    ms.add_argument("--groups", type=int, default=36, help="number of task groups to count (paper: 36)")
    ms.add_argument("--obs-dim", type=int, default=39)
    ms.add_argument("--act-dim", type=int, default=4)
    ms.set_defaults(fn=cmd_model_summary)

    t = sub.add_parser("train", help="train a FlowDPT (torchrun for several processes)")
    t.add_argument("--config", help="YAML with TrainConfig fields (model/data/optim sections)")
    t.add_argument("--data", help="dataset directory (data.root)")
    t.add_argument("--out", help="run directory (out_dir)")
    t.add_argument("--preset", help="model preset: tiny, small, paper")
    t.add_argument("--steps", type=int)
    t.add_argument("--batch-size", type=int)
    t.add_argument("--lr", type=float)
    t.add_argument("--context-len", type=int)
    t.add_argument("--device")
    t.add_argument("--seed", type=int)
    t.add_argument("--obs-norm", choices=["task", "group", "none"])
    t.add_argument("--resume", action="store_true", help="continue from the run directory's latest checkpoint")
    t.add_argument("--fresh", action="store_true", help="replace the run already in --out instead of refusing")
    t.add_argument("--no-progress", action="store_true")
    t.set_defaults(fn=cmd_train)


def cmd_model_summary(a: argparse.Namespace) -> int:
    import torch
    from ..model import FlowDPT, preset
    if a.checkpoint:
        from ..training import load_checkpoint
        model = load_checkpoint(a.checkpoint)[0]
    else:
        with torch.device("meta"):
            model = FlowDPT(preset(a.preset, groups={f"group{i}": [a.obs_dim, a.act_dim] for i in range(a.groups)}))
    cfg, groups = model.cfg, len(model.cfg.groups)
    total, core = model.num_params(), model.num_params(exclude_groups=True)
    per_group = (total - core) / max(groups, 1)
    print(f"layers {cfg.n_layers}  heads {cfg.n_heads}  d_model {cfg.d_model}  d_ff {cfg.d_ff}  "
          f"context {cfg.context_len}  emb obs/act/rew {cfg.obs_emb}/{cfg.act_emb}/{cfg.rew_emb}")
    print(f"transformer + BOS: {core:,}")
    print(f"per group (encoders + {cfg.head} head): {per_group:,.0f} x {groups} groups")
    print(f"total: {total:,}")
    if not a.checkpoint and a.preset == "paper":
        print(f"paper: 928,053,513 -> ratio {total / 928_053_513:.4f}")
    return 0


def cmd_train(a: argparse.Namespace) -> int:
    from ..model import preset
    from ..training import TrainConfig, train
    cfg = TrainConfig.from_yaml(a.config) if a.config else TrainConfig()
    if a.preset:
        cfg.model = preset(a.preset, groups=cfg.model.groups)
    if a.context_len:
        cfg.model.context_len = a.context_len
    for section, k, v in ((cfg.data, "root", a.data), (cfg.data, "obs_norm", a.obs_norm), (cfg, "out_dir", a.out),
                          (cfg, "steps", a.steps), (cfg, "batch_size", a.batch_size), (cfg, "device", a.device),
                          (cfg, "seed", a.seed), (cfg.optim, "lr", a.lr)):
        if v is not None:
            setattr(section, k, v)
    path = train(cfg, resume=a.resume, progress=not a.no_progress, fresh=a.fresh)
    if path:
        print(f"checkpoint: {path}")
    return 0
