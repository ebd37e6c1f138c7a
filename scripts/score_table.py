#!/usr/bin/env python
"""Score tables: per task of one suite, the random and demonstrator returns measured here beside the authors'
reference scores, the suite's acceptance check, and with ``--write`` the measured scores stored as package data
(they fill the tasks' random_score / demonstrator_score).

    OMP_NUM_THREADS=1 python scripts/score_table.py --suite mujoco [--tasks 'mujoco/*'] [--episodes 10] [--write]

Suites (default --episodes), what they measure and their acceptance:

  mujoco (10)      uniform random actions in the action box against the shipped actor (data/mujoco/<Env>-v4.npz,
                   deterministic); norm = (demonstrator - reference random) / (reference expert - reference
                   random) >= 0.8 on InvertedPendulum, InvertedDoublePendulum, Reacher, Swimmer, Hopper, HalfCheetah.
  metadrive (10)   uniform random in [-1, 1]^2 against the task's params["demonstrator"] (PPO expert or idm; another
                   with --demonstrator, then no --write); the demonstrator arrives in >= 90 % of the episodes on
                   every training map.
  kinetix (30)     uniform random in [-1, 1]^6 against the shipped actor (a level's episodes repeat); normalised
                   >= 0.8. --runs DIR reads the training logs (DIR/<level>/train_log.json) of
                   scripts/train_kinetix_demonstrators.py for the status of unshipped levels; --markdown FILE.
  sinergym (4)     uniform random in [-1, 1] against SinerGym's RBC5Zone, episode k reset with seed + k (one month
                   each); the states both visit in the train tasks give each building's fixed observation mean/std
                   (written with --write once every train task of a building has run). Our reward is SinerGym
                   3.5.1's default LinearReward, so the reference columns are for scale only.
  metaworld (10)   episode k of 100 steps on goal k of the class's ML45 goal table (goal hidden from the agent,
                   shown to the demonstrator), random on the same goals; success = solved at any step; demonstrator
                   success >= 90 % on at least 45 of 50 classes. --ml1 also scores the ML1 held-out goals.
  controlgym (20)  reset seeds 0..N-1 of uniform random actions and of the LQR demonstrator; cost = -return; random
                   cost >= 10x demonstrator cost on every task. --perturbed N also scores the first N variants of
                   each perturbed family (max(2, episodes // 4) episodes).
  citylearn (5)    random-policy episodes per task (0: compare with the reference random score) against the LP
                   demonstrator (one episode, deterministic); LP >= reference expert on >= 80 % of the tasks and
                   above random on all. --fill-random measures only the missing random scores in scores.json.
  ib (10)          random and the shipped PPO demonstrator per setpoint; within 5 % of the reference expert on
                   every setpoint (scores are negative: return >= 1.05 * expert).

The scores files are rewritten after every task (citylearn and ib: once, at the end), so nothing is lost on a crash.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

DOMAINS = Path(__file__).resolve().parents[1] / "flowdpt" / "tasks" / "domains"
EPISODES = {"mujoco": 10, "metadrive": 10, "kinetix": 30, "sinergym": 4, "metaworld": 10, "controlgym": 20,
            "citylearn": 5, "ib": 10}


def _fmt(x, spec: str = ".4g") -> str:
    return "-" if x is None else format(x, spec)


def _store(path: Path, key: str, row: dict, reread: bool = False, scores: dict | None = None) -> dict:
    """Put ``row`` under ``key`` in the flat scores file ``path`` and rewrite it (sorted keys)."""
    if reread or scores is None:  # re-read: concurrent runs may share the file
        scores = json.loads(path.read_text()) if path.exists() else {}
    scores[key] = row
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(scores, indent=1, sort_keys=True) + "\n")
    return scores


# ------------------------------------------------------------------------------------------------ mujoco
def mujoco(a: argparse.Namespace) -> None:
    from flowdpt.collection import score_rollouts
    from flowdpt.errors import FlowDPTError
    from flowdpt.tasks import get_task, select_tasks
    from flowdpt.tasks.domains import mujoco as mjd
    required = ("InvertedPendulum", "InvertedDoublePendulum", "Reacher", "Swimmer", "Hopper", "HalfCheetah")
    out = DOMAINS / mjd.SCORES_FILE
    scores = json.loads(out.read_text()) if out.exists() else {}
    rows = []
    print(f"{'task':42s} {'split':5s} {'random':>10s} {'demo':>10s} {'ref_rnd':>9s} {'ref_exp':>9s} {'norm':>6s}  "
          f"status")
    for task in select_tasks(a.tasks or "mujoco/*"):
        env_id = task.params["env_id"]
        if env_id in mjd.NOT_RUNNABLE:
            print(f"{task.short_name:42s} {task.split:5s} {'':>10s} {'':>10s}  not runnable: {mjd.NOT_RUNNABLE[env_id]}")
            continue
        t0 = time.perf_counter()
        rand = score_rollouts(task, "random", a.episodes, np.random.SeedSequence([a.seed, 1]))[0]
        try:
            demo = score_rollouts(task, "demonstrator", a.episodes, np.random.SeedSequence([a.seed, 2]))[0]
            status = "ok"
        except FlowDPTError:
            demo, status = None, "no demonstrator shipped"
        ref = get_task(env_id).reference or {}
        norm = None
        if demo is not None and ref.get("expert_score") is not None:
            norm = (np.mean(demo) - ref["random_score"]) / (ref["expert_score"] - ref["random_score"])
            if env_id.split("-v")[0] in required and task.split == "train":
                status = "PASS" if norm >= 0.8 else "below 0.8"
        row = {"task": task.name, "split": task.split, "random_score": float(np.mean(rand)),
               "random_score_std": float(np.std(rand)), "episodes": a.episodes,
               "reference_random_score": ref.get("random_score"), "reference_expert_score": ref.get("expert_score")}
        if demo is not None:
            row.update(demonstrator_score=float(np.mean(demo)), demonstrator_score_std=float(np.std(demo)),
                       normalized_vs_reference=None if norm is None else float(norm))
        rows.append(row)
        print(f"{task.short_name:42s} {task.split:5s} {np.mean(rand):10.1f} "
              f"{_fmt(row.get('demonstrator_score'), '10.1f'):>10s} {_fmt(ref.get('random_score'), '9.1f'):>9s} "
              f"{_fmt(ref.get('expert_score'), '9.1f'):>9s} {_fmt(norm, '6.2f'):>6s}  {status}  "
              f"({time.perf_counter() - t0:.0f} s)", flush=True)
        if a.write:
            scores = _store(out, task.name, {k: v for k, v in row.items() if k not in ("task", "split")},
                            scores=scores)
    req = [r for r in rows if r["split"] == "train" and r["task"].endswith("-v4")
           and r["task"].split("/")[1].split("-v")[0] in required]
    ok = [r for r in req if (r.get("normalized_vs_reference") or -1) >= 0.8]
    print(f"required demonstrators >= 0.8 of the reference (normalised): {len(ok)} / {len(required)}")


# --------------------------------------------------------------------------------------------- metadrive
def metadrive(a: argparse.Namespace) -> None:
    from flowdpt.collection import score_rollouts
    from flowdpt.errors import FlowDPTError
    from flowdpt.tasks import select_tasks
    from flowdpt.tasks.domains import metadrive as mdd
    bar, out = 0.9, DOMAINS / mdd.SCORES_FILE
    chosen = a.demonstrator or "task"
    if chosen not in ("task",) + tuple(mdd.DEMONSTRATORS):
        raise FlowDPTError(f"--demonstrator {chosen!r}: expected task or one of {', '.join(mdd.DEMONSTRATORS)}")
    if a.write and chosen != "task":
        raise FlowDPTError("--write stores the tasks' own demonstrators' scores: drop --demonstrator")
    rows = []
    print(f"{'task':12s} {'split':5s} {'demo':6s} {'random':>7s} {'demo_ret':>8s} {'arrive':>6s} {'ref_rnd':>7s} "
          f"{'ref_exp':>7s}  status")
    for task in select_tasks(a.tasks or "metadrive/*"):
        kind = task.params["demonstrator"] if chosen == "task" else chosen
        task_run = task.replace(params={**task.params, "demonstrator": kind})
        t0 = time.perf_counter()
        rand, rand_ok = score_rollouts(task_run, "random", a.episodes, np.random.SeedSequence([a.seed, 1]))
        demo, demo_ok = score_rollouts(task_run, "demonstrator", a.episodes, np.random.SeedSequence([a.seed, 2]))
        arrive = float(np.mean(demo_ok))
        ref = task.reference or {}
        status = ("PASS" if arrive >= bar else "FAIL") if task.split == "train" else "(test)"
        row = {"task": task.name, "split": task.split, "demonstrator": kind, "episodes": a.episodes,
               "random_score": float(np.mean(rand)), "random_score_std": float(np.std(rand)),
               "random_arrive_rate": float(np.mean(rand_ok)),
               "demonstrator_score": float(np.mean(demo)), "demonstrator_score_std": float(np.std(demo)),
               "demonstrator_arrive_rate": arrive,
               "reference_random_score": ref.get("random_score"), "reference_expert_score": ref.get("expert_score")}
        rows.append(row)
        nan = float("nan")
        print(f"{task.short_name:12s} {task.split:5s} {kind:6s} {row['random_score']:7.1f} "
              f"{row['demonstrator_score']:8.1f} {arrive:6.0%} {ref.get('random_score', nan):7.1f} "
              f"{ref.get('expert_score', nan):7.1f}  {status}  ({time.perf_counter() - t0:.0f} s)", flush=True)
        if a.write:
            _store(out, task.name, {k: v for k, v in row.items() if k not in ("task", "split")}, reread=True)
    train = [r for r in rows if r["split"] == "train"]
    ok = [r for r in train if r["demonstrator_arrive_rate"] >= bar]
    print(f"training maps where the demonstrator arrives in >= {bar:.0%} of {a.episodes} episodes: "
          f"{len(ok)} / {len(train)}")


# ----------------------------------------------------------------------------------------------- kinetix
def _kinetix_status(task, runs: Path | None, score: float | None, bar: float) -> str:
    log_path = runs / task.short_name / "train_log.json" if runs else None
    log = json.loads(log_path.read_text()) if log_path and log_path.exists() else None
    spent = f"{log['env_steps'] / 1e6:.2f}M steps" if log else ""  # wall times vary with the machine's load
    if score is not None:
        return ("shipped" if score >= bar else "below 0.8") + (f" (trained {spent})" if log else "")
    if log is None:
        return "not trained"
    if "stopped" not in log:
        return f"interrupted at {spent} (rerun the training command to resume)"
    if log.get("stopped") == "solved":
        return f"solved in {spent}, not shipped"
    best = log.get("best", {}).get("return", float("nan"))
    return f"unsolved after {spent} (best return {best:+.0f}): needs a larger budget"


def kinetix(a: argparse.Namespace) -> None:
    from flowdpt.collection import score_rollouts
    from flowdpt.tasks import select_tasks
    from flowdpt.tasks.domains import kinetix as kx
    bar, out = 0.8, DOMAINS / kx.SCORES_FILE
    old = json.loads(out.read_text()) if out.exists() else {}
    lines = ["| task | group | split | ref random | random | ref expert | demonstrator | normalised | status |",
             "|---|---|---|---|---|---|---|---|---|"]
    print(f"{'task':34s} {'split':5s} " + " ".join(f"{h:>7s}" for h in ("ref_rnd", "random", "ref_exp", "demo", "norm"))
          + "  status")
    for task in select_tasks(a.tasks or "kinetix/*", domain=kx.DOMAIN):
        t0 = time.perf_counter()
        ref = task.reference or {}
        rand, _ = score_rollouts(task, "random", a.episodes, np.random.SeedSequence([a.seed, 1]))
        row = {"episodes": a.episodes, "random_score": float(np.mean(rand)), "random_score_std": float(np.std(rand)),
               "reference_random_score": ref.get("random_score"), "reference_expert_score": ref.get("expert_score")}
        demo = norm = None
        if kx.has_demonstrator(task.short_name):
            d, ok = score_rollouts(task, "demonstrator", a.episodes, np.random.SeedSequence([a.seed, 2]))
            demo = float(np.mean(d))
            norm = (demo - ref["random_score"]) / (ref["expert_score"] - ref["random_score"])
            row.update(demonstrator_score=demo, demonstrator_success_rate=float(np.mean(ok)), normalised=norm)
        st = _kinetix_status(task, a.runs, norm, bar)
        cells = [_fmt(x, "+.2f") for x in (ref.get("random_score"), row["random_score"], ref.get("expert_score"),
                                           demo, norm)]
        print(f"{task.short_name:34s} {task.split:5s} " + " ".join(f"{c:>7s}" for c in cells)
              + f"  {st}  ({time.perf_counter() - t0:.0f} s)", flush=True)
        lines.append(f"| {task.short_name} | {task.group} | {task.split} | " + " | ".join(cells) + f" | {st} |")
        if a.write:
            old = _store(out, task.name, row, scores=old)
    if a.markdown:
        a.markdown.write_text("\n".join(lines) + "\n")


# ---------------------------------------------------------------------------------------------- sinergym
def _sinergym_run(task, policy: str, episodes: int, seed: int):
    """Returns, months, steps/s, the raw observations the policy saw and the env's observation variables."""
    from flowdpt.tasks import policy_episodes
    from flowdpt.tasks.domains import sinergym as sgd
    env = sgd.make_env(task, seed, normalise=False)
    try:
        env.action_space.seed(seed)
        base = sgd.RBCDemonstrator(env) if policy == "demonstrator" else (lambda _o: env.action_space.sample())
        seen: list[np.ndarray] = []
        months: list[int] = []

        def act(obs):
            seen.append(np.asarray(obs, np.float64))
            return base(obs)

        t0 = time.perf_counter()
        eps = []
        for k in range(episodes):  # one at a time, to read each episode's month
            eps += policy_episodes(env, act, 1, seed + k)
            months.append(env.month)
        dt = time.perf_counter() - t0
        names = list(env.observation_variables)
    finally:
        env.close()
    steps = sum(e.steps for e in eps)
    return [e.ret for e in eps], months, steps / dt, np.stack(seen), names


def sinergym(a: argparse.Namespace) -> None:
    from flowdpt.tasks import select_tasks
    from flowdpt.tasks.domains import sinergym as sgd
    std_floor = 1e-6  # a variable that never moves in the train tasks is left unscaled
    scores_path, norm_path = DOMAINS / sgd.SCORES_FILE, DOMAINS / sgd.NORM_FILE
    scores = json.loads(scores_path.read_text()) if scores_path.exists() else {}
    norms = json.loads(norm_path.read_text()) if norm_path.exists() else {}
    tasks = select_tasks(a.tasks or "sinergym/*", domain=sgd.DOMAIN)
    pooled: dict[str, list[np.ndarray]] = {}
    variables: dict[str, list[str]] = {}
    print(f"{'task':30s} {'split':5s} {'months':>9s} {'random':>9s} {'rbc':>9s} {'ref_rnd':>8s} {'ref_exp':>8s} "
          f"{'steps/s':>8s}", flush=True)
    for task in tasks:
        t0 = time.perf_counter()
        rand, months_r, sps_r, obs_r, names = _sinergym_run(task, "random", a.episodes, a.seed)
        demo, months_d, sps_d, obs_d, _ = _sinergym_run(task, "demonstrator", a.episodes, a.seed)
        assert months_r == months_d  # same seeds, same months: the two policies face the same episodes
        ref = task.reference or {}
        b = task.params["building"]
        if task.split == "train":
            pooled.setdefault(b, []).extend([obs_r, obs_d])
        row = {"episodes": a.episodes, "seed": a.seed, "months": months_r,
               "random_score": float(np.mean(rand)), "random_score_std": float(np.std(rand)),
               "random_returns": [float(x) for x in rand],
               "demonstrator_score": float(np.mean(demo)), "demonstrator_score_std": float(np.std(demo)),
               "demonstrator_returns": [float(x) for x in demo], "demonstrator": "RBC5Zone",
               "reference_random_score": ref.get("random_score"), "reference_expert_score": ref.get("expert_score"),
               "steps_per_s": round(float((sps_r + sps_d) / 2), 1)}
        print(f"{task.short_name:30s} {task.split:5s} {','.join(map(str, months_r)):>9s} {row['random_score']:9.1f} "
              f"{row['demonstrator_score']:9.1f} {ref.get('random_score', float('nan')):8.0f} "
              f"{ref.get('expert_score', float('nan')):8.0f} {row['steps_per_s']:8.0f}  "
              f"({time.perf_counter() - t0:.0f} s)", flush=True)
        if a.write:
            scores = _store(scores_path, task.name, row, scores=scores)
        variables.setdefault(b, names)
    for b, chunks in pooled.items():
        trained = {t.name for t in tasks if t.params["building"] == b and t.split == "train"}
        every = {f"{sgd.DOMAIN}/{n}" for n in (f"{b}-{w}_{s}" for w, specs in sgd.TASK_MONTHS[b].items()
                                                if w != sgd.TEST_WEATHER for s in specs)}
        x = np.concatenate(chunks)
        mean, std = x.mean(0), x.std(0)
        std = np.where(std < std_floor, 1.0, std)
        print(f"{b}: normalisation from {len(x)} states of {len(trained)} train tasks")
        for v, m, s in zip(variables[b], mean, std):
            print(f"  {v:40s} mean {m:14.4f} std {s:14.4f}")
        if a.write and trained == every:
            norms = _store(norm_path, b, {"variables": variables[b], "mean": mean.tolist(), "std": std.tolist(),
                                          "states": int(len(x)), "tasks": sorted(trained),
                                          "policies": ["random", "RBC5Zone"], "episodes_per_policy": a.episodes,
                                          "seed": a.seed}, scores=norms)
        elif a.write:
            print(f"  (not written: only {len(trained)} of the {len(every)} train tasks ran)")


# ------------------------------------------------------------------------------------- metaworld, controlgym
def _pick(pattern: str, restrict: str | None) -> list:
    """The suite's tasks, restricted to those ``--tasks`` selects."""
    from flowdpt.tasks import select_tasks
    tasks = select_tasks(pattern)
    if restrict:
        keep = {t.name for t in select_tasks(restrict)}
        tasks = [t for t in tasks if t.name in keep]
    return tasks


def _episode(env, policy, seed: int):
    """(return, success at any step, length) of one episode."""
    from flowdpt.tasks import policy_episodes
    (ep,) = policy_episodes(env, policy, 1, seed)
    return ep.ret, float(ep.info.get("success", 0.0)), ep.steps


def _write_suite(path: Path, suite: str, protocol: str, scores: dict) -> None:
    old = json.loads(path.read_text())["tasks"] if path.exists() else {}
    old.update(scores)
    path.write_text(json.dumps({"suite": suite, "protocol": protocol, "tasks": dict(sorted(old.items()))},
                               indent=1) + "\n")
    print(f"wrote {path} ({len(old)} tasks)")


def _metaworld_scores(tasks, episodes: int) -> dict:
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
                ret, succ, n = _episode(env, pol, k)
                steps += n
                rows[kind].append((ret, succ))
            env.close()
        dt = time.perf_counter() - t0
        r, d = np.asarray(rows["random"]), np.asarray(rows["demonstrator"])
        out[task.name] = row = {
            "random_score": float(r[:, 0].mean()), "random_score_std": float(r[:, 0].std()),
            "random_success": float(r[:, 1].mean()),
            "demonstrator_score": float(d[:, 0].mean()), "demonstrator_score_std": float(d[:, 0].std()),
            "demonstrator_success": float(d[:, 1].mean()), "episodes": episodes,
            "steps_per_second": steps / dt,
        }
        ref = task.reference or {}
        print(f"{task.short_name:30s} {task.split:5s} {row['demonstrator_success']:6.0%} {row['random_success']:6.0%} "
              f"{row['demonstrator_score']:8.1f} {row['random_score']:7.1f} "
              f"{_fmt(ref.get('expert_score')):>8s} {_fmt(ref.get('random_score')):>7s} {row['steps_per_second']:7.0f}",
              flush=True)
    return out


def metaworld(a: argparse.Namespace) -> None:
    from flowdpt.tasks.domains import metaworld as mwm
    print(f"Meta-World v3 (metaworld {mwm._installed_version()}): {a.episodes} episodes x "
          f"{mwm.EPISODE_LENGTH} steps per class, goal k = ML45 goal k, goal hidden from the agent")
    print(f"{'class':30s} {'split':5s} {'demo':>6s} {'rand':>6s} {'demo_ret':>8s} {'rand_ret':>7s} "
          f"{'ref_exp':>8s} {'ref_rnd':>7s} {'steps/s':>7s}")
    sc = _metaworld_scores(_pick("metaworld/*", a.tasks), a.episodes)
    good = sum(v["demonstrator_success"] >= 0.9 for v in sc.values())
    print(f"classes with demonstrator success >= 90 %: {good} / {len(sc)} "
          f"(acceptance: >= 45 of 50) -> {'PASS' if good >= 45 and len(sc) == 50 else 'see above'}")
    print(f"mean demonstrator success {np.mean([v['demonstrator_success'] for v in sc.values()]):.3f}")
    if a.ml1:
        print("ML1 held-out goals (metaworld-ml1/*):")
        sc.update(_metaworld_scores(_pick("metaworld-ml1/*", a.tasks), a.episodes))
    if a.write:
        _write_suite(DOMAINS / mwm.SCORES_FILE, f"metaworld=={mwm._installed_version()}",
                     f"{a.episodes} episodes x 100 steps, episode k on goal k, goal hidden; success at any step", sc)


def _controlgym_scores(tasks, episodes: int) -> dict:
    out = {}
    for task in tasks:
        t0 = time.perf_counter()
        env = task.make_env(0)
        demo = task.make_demonstrator(env)
        env.action_space.seed(12345)
        rand = [_episode(env, lambda _o: env.action_space.sample(), k)[0] for k in range(episodes)]
        dem = [_episode(env, demo, k)[0] for k in range(episodes)]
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


def controlgym(a: argparse.Namespace) -> None:
    from flowdpt.tasks.domains import controlgym as cgm
    print(f"ControlGym: {a.episodes} episodes per policy; cost = -return; ratio = random cost / "
          f"demonstrator cost; ref_exp / ref_rnd = the authors' expert_score / random_score (returns)")
    print(f"{'task':36s} {'split':5s} {'group':18s} {'rand_cost':>10s} {'demo_cost':>10s} {'ratio':>9s} "
          f"{'':4s} {'ref_exp':>10s} {'ref_rnd':>9s} {'lqr':17s} {'radius':8s} {'steps/s':>7s}")
    sc = _controlgym_scores(_pick("controlgym/*", a.tasks), a.episodes)
    bad = [k for k, v in sc.items() if v["cost_ratio"] < 10]
    print(f"tasks where the demonstrator beats random by >= 10x in cost: {len(sc) - len(bad)} / {len(sc)}"
          f" -> {'PASS' if not bad else 'FAIL: ' + ', '.join(bad)}")
    if a.perturbed:
        print(f"perturbed variants (first {a.perturbed} of each family):")
        fam: dict[str, list] = {}
        for t in _pick("controlgym-perturbed/*", a.tasks):
            fam.setdefault(t.params["base_task"], []).append(t)
        variants = [t for ts in fam.values() for t in ts[:a.perturbed]]
        sc.update(_controlgym_scores(variants, max(2, a.episodes // 4)))
    if a.write:
        _write_suite(DOMAINS / cgm.SCORES_FILE, "controlgym==1.0.0",
                     f"{a.episodes} episodes, reset seeds 0..N-1; random = uniform in the action box", sc)


# ------------------------------------------------------------------------------------------ citylearn, ib
def _rollout(env, policy, seed: int) -> tuple[float, int]:
    from flowdpt.tasks import policy_episodes
    (ep,) = policy_episodes(env, policy, 1, seed)
    return ep.ret, ep.steps


def _random_policy(env, seed: int):
    rng = np.random.default_rng(seed)
    lo, hi = env.action_space.low, env.action_space.high
    return lambda obs: rng.uniform(lo, hi).astype(np.float32)


def _markdown(rows: list[dict], cols: list[tuple[str, str, str]]) -> str:
    head = " | ".join(h for h, _, _ in cols)
    lines = [f"| {head} |", "|" + "|".join("---" for _ in cols) + "|"]
    for r in rows:
        lines.append("| " + " | ".join(format(r[k], f) if f else str(r[k]) for _, k, f in cols) + " |")
    return "\n".join(lines)


def _write_table_scores(path: Path, rows: list[dict], demo_std_key: str | None) -> None:
    """The whole scores.json of the table, keyed by the tasks' short names."""
    out = {}
    for r in rows:
        out[r["task"]] = {"random_score": r["random"], "random_score_std": r["random_std"],
                          "demonstrator_score": r["demo"], "episodes": r["episodes"],
                          "reference_random_score": r["ref_random"], "reference_expert_score": r["ref_expert"]}
        if demo_std_key:
            out[r["task"]]["demonstrator_score_std"] = r[demo_std_key]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {path}")


def _single_threaded() -> None:
    try:
        import torch
        torch.set_num_threads(1)
    except ImportError:
        pass
    from flowdpt.tasks import get_task
    get_task("citylearn/2022_phase_1_task_00")  # load the registry


def _fill_random(path: Path, pattern: str, episodes: int, seed: int) -> None:
    """Measure the random score of every task in ``path`` (matching ``pattern``) that has none yet, in place."""
    from flowdpt.tasks import select_tasks
    scores = json.loads(path.read_text())
    for task in select_tasks(pattern):
        row = scores.get(task.short_name)
        if row is None or row.get("random_score") is not None:
            continue
        env = task.make_env(seed)
        t0 = time.perf_counter()
        rand = [_rollout(env, _random_policy(env, seed + k), seed + k)[0] for k in range(episodes)]
        row.update(random_score=float(np.mean(rand)), random_score_std=float(np.std(rand)), random_episodes=episodes)
        path.write_text(json.dumps(scores, indent=1) + "\n")  # after every task: nothing lost on a crash
        print(f"  {task.short_name}: random {row['random_score']:.1f} (ref {row['reference_random_score']:.1f}), "
              f"demo {row['demonstrator_score']:.1f}, {time.perf_counter() - t0:.0f} s", flush=True)


def citylearn(a: argparse.Namespace) -> None:
    from flowdpt.tasks import select_tasks
    _single_threaded()
    pattern, path = a.tasks or "citylearn/*", DOMAINS / "data" / "citylearn" / "scores.json"
    if a.fill_random:
        _fill_random(path, pattern, max(a.episodes, 1), a.seed)
        return
    partial = a.json.with_suffix(".citylearn.partial.json") if a.json else None
    t0 = time.perf_counter()
    rows = []
    for task in select_tasks(pattern):
        env = task.make_env(a.seed)
        rand = [_rollout(env, _random_policy(env, a.seed + k), a.seed + k)[0] for k in range(a.episodes)]
        # --episodes 0 (a quick LP-only pass): compare with the reference random score instead
        zero = _rollout(env, lambda o: np.zeros(env.action_space.shape, np.float32), a.seed)[0] if rand \
            else float("nan")
        rand_mean = float(np.mean(rand)) if rand else float(task.reference["random_score"])
        demo = task.make_demonstrator(env)
        c0 = time.process_time()
        dret, n = _rollout(env, demo, a.seed)  # the simulation and the LP are deterministic: one episode
        dt = time.process_time() - c0  # CPU time: wall time means little on a shared machine
        ref = task.reference
        rows.append({"task": task.short_name, "split": task.split, "ref_random": ref["random_score"],
                     "ref_expert": ref["expert_score"], "random": float(np.mean(rand)) if rand else float("nan"),
                     "random_std": float(np.std(rand)) if rand else float("nan"), "zero": zero, "demo": dret,
                     "demo_vs_ref": dret - ref["expert_score"], "ok_expert": dret >= ref["expert_score"],
                     "ok_random": dret > rand_mean, "ms_per_step": 1000 * dt / n,
                     "lp_ms_per_solve": 1000 * demo.cpu_seconds / max(demo.solves, 1), "episodes": a.episodes})
        if partial:
            partial.write_text(json.dumps(rows, indent=1, default=float))
        print(f"  {task.short_name}: demo {dret:.1f} (ref {ref['expert_score']:.1f}), random {rand_mean:.1f}, "
              f"CPU {1000 * dt / n:.1f} ms/step (LP {1000 * demo.cpu_seconds / max(demo.solves, 1):.1f} ms/solve)",
              flush=True)
    summ = {"tasks": len(rows), "demo_ge_ref_expert": sum(r["ok_expert"] for r in rows),
            "demo_gt_random": sum(r["ok_random"] for r in rows)}
    summ["pass"] = (summ["demo_ge_ref_expert"] >= 0.8 * len(rows)) and summ["demo_gt_random"] == len(rows)
    print(f"\nCityLearn ({time.perf_counter() - t0:.0f} s wall): LP demonstrator (1 episode; deterministic), "
          f"random ({a.episodes} episodes), zero action, reference")
    print(_markdown(rows, [("task", "task", ""), ("split", "split", ""), ("ref random", "ref_random", ".1f"),
                           ("ref expert", "ref_expert", ".1f"), ("random", "random", ".1f"), ("zero", "zero", ".1f"),
                           ("LP demo", "demo", ".1f"), ("demo - ref expert", "demo_vs_ref", "+.1f"),
                           ("≥ ref expert", "ok_expert", ""), ("> random", "ok_random", ""),
                           ("CPU ms/step env+LP", "ms_per_step", ".1f"), ("CPU ms/LP solve", "lp_ms_per_solve", ".1f")]))
    print(json.dumps(summ))
    if a.write:
        _write_table_scores(path, rows, None)
    if a.json:
        a.json.write_text(json.dumps({"citylearn": {"rows": rows, "summary": summ}}, indent=1, default=float))


def ib(a: argparse.Namespace) -> None:
    from flowdpt.tasks import select_tasks
    _single_threaded()
    t0 = time.perf_counter()
    rows = []
    for task in sorted(select_tasks(a.tasks or "industrial_benchmark/*"), key=lambda t: t.params["setpoint"]):
        env = task.make_env(a.seed)
        rand = [_rollout(env, _random_policy(env, a.seed + k), a.seed + k)[0] for k in range(a.episodes)]
        demo = task.make_demonstrator(env)
        dem = [_rollout(env, demo, a.seed + 1000 + k)[0] for k in range(a.episodes)]
        ref = task.reference
        d = float(np.mean(dem))
        rows.append({"task": task.short_name, "setpoint": task.params["setpoint"], "split": task.split,
                     "ref_random": ref["random_score"], "ref_expert": ref["expert_score"],
                     "random": float(np.mean(rand)), "random_std": float(np.std(rand)), "demo": d,
                     "demo_std": float(np.std(dem)), "pct_of_ref": 100.0 * ref["expert_score"] / d,
                     "ok": d >= 1.05 * ref["expert_score"], "episodes": a.episodes})
    summ = {"tasks": len(rows), "within_5pct": sum(r["ok"] for r in rows)}
    summ["pass"] = summ["within_5pct"] == len(rows)
    print(f"\nIndustrial Benchmark ({time.perf_counter() - t0:.0f} s): PPO demonstrator and random, "
          f"{a.episodes} episodes each")
    print(_markdown(rows, [("task", "task", ""), ("split", "split", ""), ("ref random", "ref_random", ".1f"),
                           ("ref expert", "ref_expert", ".1f"), ("random", "random", ".1f"), ("PPO demo", "demo", ".1f"),
                           ("± std", "demo_std", ".1f"), ("ref/demo %", "pct_of_ref", ".1f"), ("within 5 %", "ok", "")]))
    print(json.dumps(summ))
    if a.write:
        _write_table_scores(DOMAINS / "data" / "ib" / "scores.json", rows, "demo_std")
    if a.json:
        a.json.write_text(json.dumps({"industrial_benchmark": {"rows": rows, "summary": summ}}, indent=1,
                                     default=float))


# ------------------------------------------------------------------------------------------------- main
SUITES = {"mujoco": mujoco, "metadrive": metadrive, "kinetix": kinetix, "sinergym": sinergym,
          "metaworld": metaworld, "controlgym": controlgym, "citylearn": citylearn, "ib": ib}
# the options only some suites read: given to another suite, they are refused rather than ignored
OWNERS = {"demonstrator": ("metadrive",), "runs": ("kinetix",), "markdown": ("kinetix",), "ml1": ("metaworld",),
          "perturbed": ("controlgym",), "fill_random": ("citylearn",), "json": ("citylearn", "ib")}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suite", required=True, choices=sorted(SUITES))
    ap.add_argument("--tasks", help="task globs (default: the whole suite; metaworld, controlgym: restricts it)")
    ap.add_argument("--episodes", type=int, help="episodes per policy and task (default: the suite's, see above)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--write", action="store_true", help="store the measured scores as package data")
    ap.add_argument("--demonstrator", help="metadrive: task (the tasks' own), expert or idm")
    ap.add_argument("--runs", type=Path, help="kinetix: training directories of unshipped levels")
    ap.add_argument("--markdown", type=Path, help="kinetix: also write the table as Markdown to this file")
    ap.add_argument("--ml1", action="store_true", help="metaworld: also the ML1 held-out goals")
    ap.add_argument("--perturbed", type=int, default=0, help="controlgym: also the first N variants per family")
    ap.add_argument("--fill-random", action="store_true", help="citylearn: only the missing random scores")
    ap.add_argument("--json", type=Path, help="citylearn, ib: also dump the rows here (citylearn: after each task)")
    a = ap.parse_args(argv)
    for opt, owners in OWNERS.items():
        if a.suite not in owners and getattr(a, opt) not in (None, False, 0):
            ap.error(f"--{opt.replace('_', '-')} belongs to --suite {' / '.join(owners)}, not {a.suite}")
    if a.episodes is None:
        a.episodes = EPISODES[a.suite]
    from flowdpt.errors import FlowDPTError
    try:
        SUITES[a.suite](a)
    except FlowDPTError as e:
        print(f"score_table: error: {e}", flush=True)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
