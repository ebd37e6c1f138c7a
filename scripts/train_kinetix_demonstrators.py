"""Train PPO demonstrators for many Kinetix levels, one after another, resumably; ship the ones that solve.

    python scripts/train_kinetix_demonstrators.py --tasks 'kinetix/s-*' --steps 3000000 [--ship]

Each level trains in ``<out>/<level>/`` (``flowdpt demonstrators train`` per level, with ``--resume``); a level
whose log says it stopped (solved, or its budget spent) is skipped, so rerunning the same command after a crash
or in the next session picks up where it was. A larger ``--steps`` than a finished run's budget continues it.
``--ship`` copies every actor whose best evaluation is >= 0.8 normalised with the reference random/expert
scores into ``flowdpt/tasks/domains/data/kinetix/``. Levels sharing a size share one compiled update through
JAX's persistent cache.
"""
from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

from flowdpt.demonstrators.ppo_jax import PPOConfig, train_kinetix_demonstrator
from flowdpt.tasks import select_tasks
from flowdpt.tasks.domains import kinetix as kx

SHIP_DIR = Path(kx.__file__).parent / kx.WEIGHTS_DIR


def normalised(task, ret: float) -> float:
    ref = task.reference or {}
    lo, hi = ref.get("random_score", task.random_score), ref.get("expert_score", task.demonstrator_score)
    return (ret - lo) / (hi - lo)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", default="kinetix/s-*")
    ap.add_argument("--steps", type=int, default=3_000_000, help="environment steps per level")
    ap.add_argument("--out", default="runs/kinetix-demonstrators")
    ap.add_argument("--dense-reward-scale", type=float, default=PPOConfig.train_dense_reward_scale,
                    help="weight of Kinetix's distance shaping in the training reward (a level stuck near its "
                         "goal may need less)")
    ap.add_argument("--ent-coef", type=float, default=PPOConfig.ent_coef)
    ap.add_argument("--ship", action="store_true", help="copy solved actors into the package data")
    ap.add_argument("--no-train", action="store_true", help="only report (and ship)")
    a = ap.parse_args()
    rows = []
    for task in select_tasks(a.tasks, domain=kx.DOMAIN):
        out = Path(a.out) / task.short_name
        log_path = out / "train_log.json"
        log = json.loads(log_path.read_text()) if log_path.exists() else {}
        done = log.get("stopped") == "solved" or (log.get("stopped") == "budget"
                                                  and log.get("config", {}).get("steps", 0) >= a.steps)
        if not a.no_train and not done:
            t0 = time.perf_counter()
            try:
                cfg = PPOConfig(steps=a.steps, train_dense_reward_scale=a.dense_reward_scale, ent_coef=a.ent_coef)
                train_kinetix_demonstrator(task.name, out, cfg=cfg, resume=True, progress=False)
            except Exception as e:  # one level's failure must not stop the others
                print(f"{task.name}: FAILED {type(e).__name__}: {e}", flush=True)
                continue
            log = json.loads(log_path.read_text())
            print(f"{task.name}: {log['stopped']} after {log['env_steps']} steps, best {log.get('best')}, "
                  f"{(time.perf_counter() - t0) / 60:.1f} min", flush=True)
        best = log.get("best")
        score = normalised(task, best["return"]) if best else None
        rows.append((task.name, log.get("stopped", "-"), log.get("env_steps", 0), score))
        if a.ship and score is not None and score >= 0.8:
            SHIP_DIR.mkdir(parents=True, exist_ok=True)
            shutil.copy(out / f"{task.short_name}.npz", SHIP_DIR / f"{task.short_name}.npz")
    for name, stopped, steps, score in rows:
        print(f"{name:40s} {stopped:8s} {steps:>10d} {'-' if score is None else f'{score:.2f}':>6s}")


if __name__ == "__main__":
    main()
