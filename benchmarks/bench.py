"""Training throughput and MFU, the layouts' per-action cost, evaluation speed and one checkpoint's action.

Usage (from a checkout): ``python benchmarks/bench.py throughput | layouts | eval CKPT | action CKPT``.

MFU = achieved model FLOP/s over this machine's measured dense matmul FLOP/s (float32 on CPU, bf16 on CUDA),
not a datasheet peak. Training FLOPs per token = 6 x parameters used per token + 6 x n_layers x T x d for
causal attention (half of the T x T score and value products, forward and backward).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from contextlib import nullcontext
from typing import Any

import numpy as np
import torch

from flowdpt.model import FlowDPT, build_model, preset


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


def _timed(fn, reps: int, device: torch.device, warmup: int = 1) -> float:
    """Seconds per call of ``fn`` over ``reps`` calls after ``warmup`` untimed ones."""
    for _ in range(warmup):
        fn()
    _sync(device)
    t = time.perf_counter()
    for _ in range(reps):
        fn()
    _sync(device)
    return (time.perf_counter() - t) / reps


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
    dt = _timed(step, steps, device, warmup=2)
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
        return envs / _timed(lambda: fn(*args), reps, device)


def action_latency(name: str, ctx: int, layout: str, device: torch.device, reps: int = 3, obs_dim: int = 17,
                   act_dim: int = 6) -> dict[str, float]:
    """Seconds per action for one env with a full context of ``ctx`` transitions (random weights: the cost does
    not depend on them). Paper layout: the last-position decode. Cached layout: ``offline`` is an action over
    the kept context; ``online`` adds the new transition to the cache as well (FIFO overwrite)."""
    cfg = preset(name, groups={"g": [obs_dim, act_dim]}, context_len=ctx, layout=layout)
    torch.manual_seed(0)
    model = build_model(cfg).to(device).eval()
    r = _Rows(1, ctx, obs_dim, act_dim, device)
    rows = torch.zeros(1, dtype=torch.long, device=device)
    amp = torch.autocast("cuda", dtype=torch.bfloat16) if device.type == "cuda" else nullcontext()

    timed = lambda fn: _timed(fn, reps, device)  # noqa: E731
    with torch.no_grad(), amp:
        if layout == "paper":
            return {"offline": timed(lambda: model.act("g", r.query_observation, r.context_observations,
                                                       r.context_actions, r.context_rewards))}
        cache = model.new_cache(1, device, torch.bfloat16 if device.type == "cuda" else torch.float32)
        model.append(cache, "g", rows, r.context_observations, r.context_actions, r.context_rewards)
        act = lambda: model.act_cached("g", cache, None, r.query_observation)  # noqa: E731

        def step():
            a = act()
            model.append(cache, "g", rows, r.query_observation[:, None], a[:, None].float(),
                         r.context_rewards[:, :1])
        return {"offline": timed(act), "online": timed(step)}


def action_flops(name: str = "paper", ctx: int = 4096, obs_dim: int = 17, act_dim: int = 6) -> dict[str, float]:
    """FLOPs of one action with a full context, per layout, counted by torch's FlopCounterMode on the meta
    device (shapes only: nothing is allocated or computed)."""
    from torch.utils.flop_counter import FlopCounterMode
    out = {}
    for layout in ("paper", "cached"):
        with torch.device("meta"):
            model = build_model(preset(name, groups={"g": [obs_dim, act_dim]}, context_len=ctx, layout=layout))
            r = _Rows(1, ctx, obs_dim, act_dim, torch.device("meta"))
            noise = torch.zeros(1, act_dim)
            cache = model.new_cache(1, "meta") if layout == "cached" else None  # set-up, not the action
            with FlopCounterMode(display=False) as fc:  # act and act_cached run under no_grad themselves
                if layout == "paper":
                    model.act("g", r.query_observation, r.context_observations, r.context_actions,
                              r.context_rewards, noise=noise)
                else:
                    model.act_cached("g", cache, None, r.query_observation, noise=noise)
        out[layout] = float(fc.get_total_flops())
    return out


def eval_throughput(checkpoint: str, tasks: str = "all", max_tasks: int = 16, seeds: int = 3, episodes: int = 1,
                    device: str = "cpu") -> dict[str, Any]:
    """Evaluation actions/s on up to ``max_tasks`` tasks of the checkpoint's largest selected group: one task
    at a time (``run_episodes``) against all of them through one forward per step (``run_batch``)."""
    from flowdpt.evaluation.evaluate import select_checkpoint_tasks
    from flowdpt.evaluation.rollout import run_batch, run_episodes
    from flowdpt.inference import Agent
    from flowdpt.tasks import get_task
    agent = Agent.load(checkpoint, device=device)
    by: dict[str, list[str]] = {}
    for n in select_checkpoint_tasks(agent.metadata, tasks):
        if not get_task(n).params.get("env_per_process"):
            by.setdefault(agent.metadata[n]["group_name"], []).append(n)
    group = max(sorted(by), key=lambda g: len(by[g]))
    chosen = [get_task(n) for n in by[group][:max_tasks]]
    out: dict[str, Any] = {"group": group, "tasks": len(chosen), "seeds": seeds, "episodes": episodes}
    for label, fn in (("one_task_at_a_time", lambda: [run_episodes(agent, t, episodes, seeds) for t in chosen]),
                      ("batched", lambda: run_batch(agent, chosen, episodes, seeds))):
        n0, t0 = agent.actions_taken, time.perf_counter()
        returns = fn()
        dt = time.perf_counter() - t0
        out[label] = {"seconds": dt, "actions": agent.actions_taken - n0,
                      "actions_per_s": (agent.actions_taken - n0) / dt}
        out[f"{label}_returns"] = [r.tolist() for r in returns]
    out["speedup"] = out["batched"]["actions_per_s"] / out["one_task_at_a_time"]["actions_per_s"]
    out["max_abs_return_diff"] = float(max(np.abs(np.subtract(a, b)).max() for a, b in
                                           zip(out["one_task_at_a_time_returns"], out["batched_returns"])))
    return out


def checkpoint_action(checkpoint: str, device: torch.device, context: int | None = None,
                      reps: int = 1) -> dict[str, Any]:
    """Load a checkpoint as the Agent does (memory-mapped weights) and time one online action with a full
    context of ``context`` transitions (default: the model's): peak resident memory of the load against the
    weights' fp32 size, and seconds per act + observe."""
    import resource
    from flowdpt.inference import Agent
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    t = time.perf_counter()
    agent = Agent.load(checkpoint, device=str(device))
    load_s = time.perf_counter() - t
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    weights = sum(p.numel() * 4 for p in agent.model.parameters())
    if context:
        agent.context_len = int(context)
    task = agent.tasks[0]
    agent.reset(task)
    rng = np.random.default_rng(0)
    L = agent.context_len
    agent.ctx_obs[:] = rng.normal(size=agent.ctx_obs.shape)
    agent.ctx_act[:] = rng.normal(size=agent.ctx_act.shape)
    agent.ctx_rew[:] = rng.normal(size=agent.ctx_rew.shape)
    agent.ctx_len[:] = L  # a full context: each act sees L transitions, each observe drops the oldest

    def step():
        agent.act(rng.normal(size=agent.obs_dim).astype(np.float32))
        agent.observe([0.0])
    seconds = _timed(step, reps, device, warmup=0)
    return {"checkpoint": str(checkpoint), "task": task, "context": L, "params": weights // 4,
            "weights_fp32_bytes": weights, "load_s": load_s, "peak_rss_before_load_bytes": rss0,
            "peak_rss_after_load_bytes": rss, "rss_over_weights": rss / weights, "online_action_s": seconds,
            "peak_rss_after_action_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024}


def run_bench(quick: bool = False, device: str = "auto", json_path: str | None = None,
              eval_checkpoint: str | None = None, eval_tasks: str = "all", layouts: bool = False,
              action_checkpoint: str | None = None, context: int | None = None) -> int:
    dev = torch.device("cuda" if torch.cuda.is_available() else "cpu") if device == "auto" else torch.device(device)
    if action_checkpoint:  # one online action of a saved checkpoint (e.g. the paper preset) and its load's memory
        r = checkpoint_action(action_checkpoint, dev, context)
        gib = 2 ** 30
        print(f"{r['checkpoint']} on {dev}: {r['params']:,} parameters ({r['weights_fp32_bytes'] / gib:.2f} GiB fp32)")
        print(f"  load {r['load_s']:.1f} s, peak RSS after load {r['peak_rss_after_load_bytes'] / gib:.2f} GiB "
              f"= {r['rss_over_weights']:.2f}x the weights (before: {r['peak_rss_before_load_bytes'] / gib:.2f} GiB)")
        print(f"  one online action at context {r['context']}: {r['online_action_s']:.2f} s (task {r['task']})")
        _write_json(json_path, {"device": str(dev), "action": r})
        return 0
    if eval_checkpoint:  # only the evaluation figure: it needs a trained checkpoint and real environments
        r = eval_throughput(eval_checkpoint, eval_tasks, device=str(dev))
        print(f"evaluation in real environments on {dev}, group {r['group']}: {r['tasks']} tasks x {r['seeds']} "
              f"seeds x {r['episodes']} episode(s)")
        for k in ("one_task_at_a_time", "batched"):
            print(f"  {k:20s} {r[k]['actions']:>8d} actions in {r[k]['seconds']:7.1f} s = "
                  f"{r[k]['actions_per_s']:8.1f} actions/s")
        print(f"  speed-up {r['speedup']:.1f}x; largest return difference {r['max_abs_return_diff']:.2g}")
        _write_json(json_path, {"device": str(dev), "eval": r})
        return 0
    if layouts:  # only the two layouts' per-action cost
        return _bench_layouts(dev, quick, json_path)
    peak_dtype = torch.bfloat16 if dev.type == "cuda" else torch.float32
    peak = matmul_flops(dev, peak_dtype)
    print(f"device {dev}; measured {str(peak_dtype).split('.')[-1]} matmul: {peak / 1e9:.1f} GFLOP/s")
    out = {"device": str(dev), "matmul_flops": peak, "train": [], "inference": []}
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
    _write_json(json_path, out)
    return 0


def _write_json(path: str | None, obj: dict[str, Any]) -> None:
    if path:
        with open(path, "w") as f:
            json.dump(obj, f, indent=1)


def _bench_layouts(dev: torch.device, quick: bool, json_path: str | None) -> int:
    out: dict[str, Any] = {"device": str(dev), "latency": []}
    print(f"per-action latency, one env, full context, Heun M=32, on {dev} (ms):")
    print(f"{'preset':7s} {'context':>7s} {'paper':>10s} {'cached offline':>15s} {'cached online':>14s} {'speed-up':>9s}")
    cases = [("tiny", 256)] if quick else [(n, c) for n in ("tiny", "small") for c in (256, 1024, 4096)]
    for name, ctx in cases:
        reps = 1 if ctx >= 4096 or quick else 3
        p = action_latency(name, ctx, "paper", dev, reps)
        c = action_latency(name, ctx, "cached", dev, 3 if quick else 10)
        row = {"preset": name, "context": ctx, "paper_s": p["offline"], "cached_offline_s": c["offline"],
               "cached_online_s": c["online"], "speedup": p["offline"] / c["offline"]}
        out["latency"].append(row)
        print(f"{name:7s} {ctx:>7d} {1e3 * row['paper_s']:>10.2f} {1e3 * row['cached_offline_s']:>15.2f} "
              f"{1e3 * row['cached_online_s']:>14.2f} {row['speedup']:>8.1f}x")
    f = action_flops("paper", 4096)
    out["flops_paper_preset_4096"] = f
    print(f"\nFLOPs per action, paper preset, context 4096 (counted): paper layout {f['paper'] / 1e12:.3f} TFLOP, "
          f"cached layout {f['cached'] / 1e9:.2f} GFLOP ({f['paper'] / f['cached']:.0f}x fewer)")
    _write_json(json_path, out)
    return 0


def main(argv: list[str] | None = None) -> int:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--device", default="auto")
    common.add_argument("--json", help="also write the numbers to this file")
    p = argparse.ArgumentParser(prog="benchmarks/bench.py", description=__doc__.splitlines()[0])
    modes = p.add_subparsers(dest="mode", required=True)
    for name, what in (("throughput", "training throughput and MFU, inference actions/s against a "
                                      "reference-style decode"),
                       ("layouts", "per-action latency and FLOPs of the paper and the cached-context layouts")):
        modes.add_parser(name, parents=[common], help=what).add_argument("--quick", action="store_true")
    ev = modes.add_parser("eval", parents=[common], help="evaluation actions/s in real environments with this "
                                                         "checkpoint, one task at a time against batched across tasks")
    ev.add_argument("checkpoint", help="a checkpoint or run directory")
    ev.add_argument("--tasks", default="all", help="task globs, or train / test / all")
    ac = modes.add_parser("action", parents=[common], help="load this checkpoint (peak RSS against its weights) "
                                                           "and time one online action with a full context")
    ac.add_argument("checkpoint", help="a checkpoint or run directory")
    ac.add_argument("--context", type=int, help="the context length (default: the checkpoint's)")
    a = p.parse_args(argv)
    if a.mode in ("throughput", "layouts"):
        return run_bench(quick=a.quick, device=a.device, json_path=a.json, layouts=a.mode == "layouts")
    if a.mode == "eval":
        return run_bench(device=a.device, json_path=a.json, eval_checkpoint=a.checkpoint, eval_tasks=a.tasks)
    return run_bench(device=a.device, json_path=a.json, action_checkpoint=a.checkpoint, context=a.context)


if __name__ == "__main__":
    from flowdpt.errors import FlowDPTError
    try:
        sys.exit(main())
    except FlowDPTError as e:
        print(f"bench: error: {e}", file=sys.stderr)
        sys.exit(2)
