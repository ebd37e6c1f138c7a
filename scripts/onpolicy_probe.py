"""The on-policy-data probe (DAgger's relabelling): does training on the model's own online rollouts keep it
from locking into a wrong task?

A trained checkpoint acts online from an empty context on every training task of a collected dataset, its
context kept across episodes as in online evaluation; each visited state is labelled with the demonstrator's
action there. The rollouts become extra history files (``history-001.h5`` ...) of a copy of the dataset, which
``flowdpt reproduce`` then trains on from scratch (measured: docs/runs/2026-12-22-onpolicy-and-diversity-probes.md;
it did no better than as many more CND episodes, so it is a probe, not a feature).

    python scripts/onpolicy_probe.py RUN/train RUN/data OUT/data --plugin examples/plugins/hidden_rotation.py
"""
from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import numpy as np

ENV_SEED0 = 50_000  # history k's environment: never an evaluation seed (0, 1, 2, ...)
NOISE_SEED0 = 777   # history k's flow noise


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoint")
    p.add_argument("data", help="the collected dataset the checkpoint was trained on")
    p.add_argument("out", help="the copy of the dataset with the rollouts added (replaced if it exists)")
    p.add_argument("--plugin", action="append", default=[])
    p.add_argument("--episodes", type=int, default=8, help="episodes per rollout history")
    p.add_argument("--histories", type=int, default=3, help="rollout histories per training task")
    a = p.parse_args()
    from flowdpt.tasks import get_task, load_plugins
    load_plugins(a.plugin)
    from flowdpt.data.format import file_sha256, metadata_path, write_history, write_json_atomic
    from flowdpt.inference import Agent
    out = Path(a.out)
    if out.exists():
        shutil.rmtree(out)
    shutil.copytree(a.data, out)
    agent = Agent.load(a.checkpoint, device="cpu", seed=12345)
    for name in agent.tasks:
        task = get_task(name)
        if task.split != "train":
            continue
        tdir = out / task.domain / task.short_name
        meta = json.loads(metadata_path(tdir).read_text())
        for k in range(a.histories):
            env_seed = ENV_SEED0 + k
            env = task.make_env(env_seed)
            demo = task.make_demonstrator(env)
            agent.reset(name, num_envs=1, seeds=[NOISE_SEED0 + k])
            rows: dict[str, list] = {"obs": [], "act": [], "rew": [], "step": [], "demo": []}
            returns = []
            for e in range(a.episodes):
                obs, _ = env.reset(seed=env_seed * 100 + e)
                demo.reset()
                done, t, total = False, 0, 0.0
                while not done:
                    act = np.asarray(agent.act(np.asarray(obs, np.float32)[None]))[0]
                    for key, v in (("obs", np.asarray(obs, np.float32)), ("act", act), ("step", t),
                                   ("demo", np.asarray(demo(obs), np.float64))):
                        rows[key].append(v)
                    obs, r, term, trunc, _ = env.step(act.astype(np.float32))
                    done = bool(term or trunc)
                    agent.observe([float(r)], [done])
                    rows["rew"].append(float(r))
                    total, t = total + float(r), t + 1
                returns.append(total)
            env.close()
            fname = f"history-{1 + k:03d}.h5"
            write_history(tdir / fname, np.stack(rows["obs"]), np.stack(rows["act"]), np.asarray(rows["rew"]),
                          np.asarray(rows["step"]), np.stack(rows["demo"]), attrs={"task_name": name})
            meta["files"][fname] = {"transitions": len(rows["rew"]), "sha256": file_sha256(tdir / fname),
                                    "episodes": a.episodes, "episode_returns": returns, "eps": [0.0] * a.episodes,
                                    "actor": f"checkpoint {a.checkpoint}"}
            meta["transitions"] += len(rows["rew"])
            norm = (np.asarray(returns) - meta["random_score"]) / (meta["demonstrator_score"] - meta["random_score"])
            print(name, k, np.round(norm, 2).tolist(), flush=True)
        write_json_atomic(metadata_path(tdir), meta)


if __name__ == "__main__":
    main()
