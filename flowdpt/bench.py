"""``flowdpt bench``: training throughput and MFU, and inference actions/s against a reference-style decode.

MFU = achieved model FLOP/s over this machine's measured dense matmul FLOP/s (float32 on CPU, bf16 on CUDA),
not a datasheet peak. Training FLOPs per token = 6 x parameters used per token + 6 x n_layers x T x d for
causal attention (half of the T x T score and value products, forward and backward).
"""
from __future__ import annotations

import json
import time
from contextlib import nullcontext
from typing import Any

import torch

from .model import FlowDPT, preset


def matmul_flops(device: torch.device, dtype: torch.dtype, n: int = 2048, reps: int = 10) -> float:
    a = torch.randn(n, n, device=device, dtype=dtype)
    b = torch.randn(n, n, device=device, dtype=dtype)
    for _ in range(2):
        a @ b
    _sync(device)
    t = time.perf_counter()
    for _ in range(reps):
        a @ b
    _sync(device)
    return 2 * n ** 3 * reps / (time.perf_counter() - t)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


class _Rows:
    """A one-group batch of random data in the shape the model trains on."""

    def __init__(self, B, L, obs_dim, act_dim, device):
        self.group, self.tasks = "bench", ["bench"] * B
        self.query_observation = torch.randn(B, obs_dim, device=device)
        self.context_observations = torch.randn(B, L, obs_dim, device=device)
        self.context_actions = torch.randn(B, L, act_dim, device=device)
        self.context_rewards = torch.randn(B, L, device=device)
        self.target_action = torch.randn(B, act_dim, device=device)


def train_throughput(name: str, device: torch.device, batch: int, steps: int, obs_dim=17, act_dim=6,
                     context_len: int | None = None) -> dict[str, Any]:
    cfg = preset(name, groups={"bench": [obs_dim, act_dim]}, **({"context_len": context_len} if context_len else {}))
    model = FlowDPT(cfg).to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    L = cfg.context_len
    rows = [_Rows(batch, L, obs_dim, act_dim, device)]
    amp = torch.autocast("cuda", dtype=torch.bfloat16) if device.type == "cuda" else nullcontext()

    def step():
        with amp if device.type == "cuda" else nullcontext():
            loss = model(rows)["loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    for _ in range(2):
        step()
    _sync(device)
    t = time.perf_counter()
    for _ in range(steps):
        step()
    _sync(device)
    dt = (time.perf_counter() - t) / steps
    T = L + 2
    tokens = batch * T
    n = model.num_params()
    flops = tokens * (6 * n + 6 * cfg.n_layers * T * cfg.d_model)
    return {"preset": name, "params": n, "batch": batch, "seq_len": T, "step_s": dt, "tokens_per_s": tokens / dt,
            "flops_per_s": flops / dt}


def inference_throughput(device: torch.device, ctx: int, envs: int, reps: int, reference: bool,
                         obs_dim=17, act_dim=6) -> float:
    cfg = preset("tiny", groups={"bench": [obs_dim, act_dim]}, context_len=ctx)
    model = FlowDPT(cfg).to(device).eval()
    r = _Rows(envs, ctx, obs_dim, act_dim, device)
    args = ("bench", r.query_observation, r.context_observations, r.context_actions, r.context_rewards)
    amp = torch.autocast("cuda", dtype=torch.bfloat16) if device.type == "cuda" else nullcontext()
    fn = model.act_all_positions if reference else model.act
    with torch.no_grad(), amp:
        fn(*args)
        _sync(device)
        t = time.perf_counter()
        for _ in range(reps):
            fn(*args)
        _sync(device)
    return envs * reps / (time.perf_counter() - t)


def run_bench(quick: bool = False, device: str = "auto", json_path: str | None = None) -> int:
    dev = torch.device("cuda" if torch.cuda.is_available() else "cpu") if device == "auto" else torch.device(device)
    peak_dtype = torch.bfloat16 if dev.type == "cuda" else torch.float32
    peak = matmul_flops(dev, peak_dtype)
    print(f"device {dev}; measured {str(peak_dtype).split('.')[-1]} matmul: {peak / 1e9:.1f} GFLOP/s")
    out: dict[str, Any] = {"device": str(dev), "matmul_flops": peak, "train": [], "inference": []}
    cpu = dev.type == "cpu"
    train_cases = [("tiny", 16, None), ("small", 2 if cpu else 16, 512 if cpu else None)]
    if quick:
        train_cases = [("tiny", 8, 128)]
    print("\ntraining (one group, AdamW step):")
    print(f"{'preset':8s} {'params':>11s} {'batch':>5s} {'seq':>5s} {'step s':>8s} {'tokens/s':>10s} "
          f"{'GFLOP/s':>9s} {'MFU':>6s}")
    for name, b, L in train_cases:
        r = train_throughput(name, dev, b, 2 if quick else 5, context_len=L)
        r["mfu"] = r["flops_per_s"] / peak
        out["train"].append(r)
        print(f"{name:8s} {r['params']:>11,d} {b:>5d} {r['seq_len']:>5d} {r['step_s']:>8.3f} "
              f"{r['tokens_per_s']:>10.0f} {r['flops_per_s'] / 1e9:>9.1f} {r['mfu']:>6.1%}")
    print("\ninference, tiny model, Heun M=32 (actions/s):")
    print(f"{'context':>7s} {'envs':>4s} {'last-position':>14s} {'every-position':>15s} {'speed-up':>9s}")
    ctxs = [256] if quick else [256, 1024, 4096]
    for ctx in ctxs:
        for envs in (1, 16):
            reps = 3 if quick else (5 if ctx < 4096 else 2)
            fast = inference_throughput(dev, ctx, envs, reps, reference=False)
            ref = inference_throughput(dev, ctx, envs, 1 if ctx >= 1024 or quick else 2, reference=True)
            out["inference"].append({"context": ctx, "envs": envs, "actions_per_s": fast,
                                     "reference_actions_per_s": ref, "speedup": fast / ref})
            print(f"{ctx:>7d} {envs:>4d} {fast:>14.1f} {ref:>15.2f} {fast / ref:>8.1f}x")
    if json_path:
        with open(json_path, "w") as f:
            json.dump(out, f, indent=1)
    return 0
