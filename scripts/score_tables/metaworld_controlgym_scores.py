"""Measure and print the Meta-World and ControlGym acceptance tables; optionally store the scores as package data.

    python scripts/score_tables/metaworld_controlgym_scores.py \
        [--domain metaworld|controlgym|all] [--episodes 10] [--cg-episodes 20] [--ml1] [--perturbed N] [--write]

Meta-World: for each of the 50 classes, ``--episodes`` episodes of 100 steps, episode k on goal k of the class's
ML45 goal table (a fresh env per goal; the goal is hidden in the agent's observation, the demonstrator is shown
it). Success = solved at any step. The random policy runs on the same goals. ``--ml1`` also scores the ML1
held-out goals. Acceptance: demonstrator success >= 90 % on at least 45 of 50 classes.

ControlGym: for each task, ``--cg-episodes`` episodes (reset seeds 0..N-1) of uniform random actions in the
action box and of the LQR demonstrator. Cost = -return. Acceptance: random cost >= 10x demonstrator cost on
every included task. ``--perturbed N`` also scores the first N variants of each perturbed family.

``--write`` stores the measured scores in flowdpt/tasks/domains/{metaworld,controlgym}_scores.json, which the
task catalog reads to fill ``Task.random_score`` / ``Task.demonstrator_score``.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

import flowdpt.tasks as T
from flowdpt.tasks.domains import controlgym as cgm
from flowdpt.tasks.domains import metaworld as mwm


def run_episode(env, policy, seed: int):
    """(return, success at any step, length) of one episode."""
    (ep,) = T.policy_episodes(env, policy, 1, seed)
    return ep.ret, float(ep.info.get("success", 0.0)), ep.steps


def metaworld_scores(tasks, episodes: int) -> dict:
    out = {}
    for task in tasks:
        t0 = time.perf_counter()
        rows = {"random": [], "demonstrator": []}
        steps = 0
        for k in range(episodes):
            env = task.replace(params={**task.params, "goal_index": k}).make_env(k)
            demo = task.make_demonstrator(env)
            env.action_space.seed(1000 + k)
            for kind, pol in (("demonstrator", demo), ("random", lambda _o: env.action_space.sample())):
                ret, succ, n = run_episode(env, pol, k)
                steps += n
                rows[kind].append((ret, succ))
            env.close()
        dt = time.perf_counter() - t0
        r = np.asarray(rows["random"])
        d = np.asarray(rows["demonstrator"])
        out[task.name] = {
            "random_score": float(r[:, 0].mean()), "random_score_std": float(r[:, 0].std()),
            "random_success": float(r[:, 1].mean()),
            "demonstrator_score": float(d[:, 0].mean()), "demonstrator_score_std": float(d[:, 0].std()),
            "demonstrator_success": float(d[:, 1].mean()), "episodes": episodes,
            "steps_per_second": steps / dt,
        }
        row = out[task.name]
        ref = task.reference or {}
        print(f"{task.short_name:30s} {task.split:5s} {row['demonstrator_success']:6.0%} {row['random_success']:6.0%} "
              f"{row['demonstrator_score']:8.1f} {row['random_score']:7.1f} "
              f"{_fmt(ref.get('expert_score')):>8s} {_fmt(ref.get('random_score')):>7s} {row['steps_per_second']:7.0f}",
              flush=True)
    return out


def controlgym_scores(tasks, episodes: int) -> dict:
    out = {}
    for task in tasks:
        t0 = time.perf_counter()
        env = task.make_env(0)
        demo = task.make_demonstrator(env)
        env.action_space.seed(12345)
        rand = [run_episode(env, lambda _o: env.action_space.sample(), k)[0] for k in range(episodes)]
        dem = [run_episode(env, demo, k)[0] for k in range(episodes)]
        steps = 2 * episodes * env.unwrapped.episode_length
        env.close()
        dt = time.perf_counter() - t0
        ratio = np.mean(rand) / np.mean(dem) if np.mean(dem) < 0 else float("inf")
        out[task.name] = {
            "random_score": float(np.mean(rand)), "random_score_std": float(np.std(rand)),
            "demonstrator_score": float(np.mean(dem)), "demonstrator_score_std": float(np.std(dem)),
            "cost_ratio": float(ratio), "lqr_method": demo.method, "closed_loop_radius": demo.radius,
            "episodes": episodes, "steps_per_second": steps / dt,
        }
        ref = task.reference or {}
        print(f"{task.short_name:36s} {task.split:5s} {task.group:18s} {-np.mean(rand):10.4g} {-np.mean(dem):10.4g} "
              f"{ratio:9.3g} {'ok' if ratio >= 10 else 'FAIL':4s} {_fmt(ref.get('expert_score')):>10s} "
              f"{_fmt(ref.get('random_score')):>9s} {demo.method:17s} {demo.radius:.6f} {steps / dt:7.0f}",
              flush=True)
    return out


def _fmt(x) -> str:
    return "-" if x is None else f"{x:.4g}"


def _write(path: Path, suite: str, protocol: str, scores: dict) -> None:
    old = json.loads(path.read_text())["tasks"] if path.exists() else {}
    old.update(scores)
    path.write_text(json.dumps({"suite": suite, "protocol": protocol, "tasks": dict(sorted(old.items()))},
                               indent=1) + "\n")
    print(f"wrote {path} ({len(old)} tasks)")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--domain", default="all", choices=["metaworld", "controlgym", "all"])
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--cg-episodes", type=int, default=20)
    ap.add_argument("--tasks", default=None, help="comma-separated globs restricting the tasks")
    ap.add_argument("--ml1", action="store_true")
    ap.add_argument("--perturbed", type=int, default=0)
    ap.add_argument("--write", action="store_true")
    args = ap.parse_args()
    here = Path(mwm.__file__).parent

    def pick(pattern):
        tasks = T.select_tasks(pattern)
        if args.tasks:
            keep = {t.name for t in T.select_tasks(args.tasks)}
            tasks = [t for t in tasks if t.name in keep]
        return tasks

    if args.domain in ("metaworld", "all"):
        print(f"Meta-World v3 (metaworld {mwm._installed_version()}): {args.episodes} episodes x "
              f"{mwm.EPISODE_LENGTH} steps per class, goal k = ML45 goal k, goal hidden from the agent")
        print(f"{'class':30s} {'split':5s} {'demo':>6s} {'rand':>6s} {'demo_ret':>8s} {'rand_ret':>7s} "
              f"{'ref_exp':>8s} {'ref_rnd':>7s} {'steps/s':>7s}")
        sc = metaworld_scores(pick("metaworld/*"), args.episodes)
        good = sum(v["demonstrator_success"] >= 0.9 for v in sc.values())
        print(f"classes with demonstrator success >= 90 %: {good} / {len(sc)} "
              f"(acceptance: >= 45 of 50) -> {'PASS' if good >= 45 and len(sc) == 50 else 'see above'}")
        print(f"mean demonstrator success {np.mean([v['demonstrator_success'] for v in sc.values()]):.3f}")
        if args.ml1:
            print("ML1 held-out goals (metaworld-ml1/*):")
            sc.update(metaworld_scores(pick("metaworld-ml1/*"), args.episodes))
        if args.write:
            _write(here / mwm.SCORES_FILE, f"metaworld=={mwm._installed_version()}",
                   f"{args.episodes} episodes x 100 steps, episode k on goal k, goal hidden; success at any step",
                   sc)
    if args.domain in ("controlgym", "all"):
        print(f"ControlGym: {args.cg_episodes} episodes per policy; cost = -return; ratio = random cost / "
              f"demonstrator cost; ref_exp / ref_rnd = the authors' expert_score / random_score (returns)")
        print(f"{'task':36s} {'split':5s} {'group':18s} {'rand_cost':>10s} {'demo_cost':>10s} {'ratio':>9s} "
              f"{'':4s} {'ref_exp':>10s} {'ref_rnd':>9s} {'lqr':17s} {'radius':8s} {'steps/s':>7s}")
        sc = controlgym_scores(pick("controlgym/*"), args.cg_episodes)
        bad = [k for k, v in sc.items() if v["cost_ratio"] < 10]
        print(f"tasks where the demonstrator beats random by >= 10x in cost: {len(sc) - len(bad)} / {len(sc)}"
              f" -> {'PASS' if not bad else 'FAIL: ' + ', '.join(bad)}")
        if args.perturbed:
            print(f"perturbed variants (first {args.perturbed} of each family):")
            fam = {}
            for t in pick("controlgym-perturbed/*"):
                fam.setdefault(t.params["base_task"], []).append(t)
            variants = [t for ts in fam.values() for t in ts[:args.perturbed]]
            sc.update(controlgym_scores(variants, max(2, args.cg_episodes // 4)))
        if args.write:
            _write(here / cgm.SCORES_FILE, "controlgym==1.0.0",
                   f"{args.cg_episodes} episodes, reset seeds 0..N-1; random = uniform in the action box", sc)


if __name__ == "__main__":
    main()
