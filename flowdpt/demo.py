"""``flowdpt demo``: the whole pipeline on the built-in families, on a CPU, with in-context RL measured.

1. Collect CND histories for every ``point-goal`` and ``linear-lqr`` task (train and held-out).
2. Train the ``tiny`` FlowDPT on the training tasks only.
3. Evaluate on the held-out tasks: online from an empty context over 10 episodes, offline with a
   demonstrator prompt, offline with a prompt from a *different* task, and offline with no context at all (the
   model must read its context: both controls should score far below the right prompt).
4. Print the table, write results.json and plots, and exit non-zero if a threshold is missed.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from .collection import CollectConfig, collect
from .console import print_table
from .evaluation.conditions import condition_jobs
from .evaluation.evaluate import summarize
from .evaluation.jobs import load_records, run_jobs
from .evaluation.scores import aggregate, group_records, iqm_ci, iqm_episode_range, run_matrix, task_means
from .tasks import select_tasks
from .training import TrainConfig, train
from .training.checkpoint import read_checkpoint_info

FAMILIES = ("point-goal", "linear-lqr")
THRESHOLDS = {"online_late": 0.8, "online_gain": 0.2, "offline": 0.7, "wrong_prompt_drop": 0.5,
              "context_gain_where_context_free_fails": 0.5}
# linear-lqr needs its context to act at all (B's direction decides the sign and axis of control): a policy of
# the query alone scores about random on its held-out systems. The demo reports on how many it is at or below
# random, and checks that the right prompt beats an empty context by a margin there.
NEEDS_CONTEXT = "linear-lqr"


def demo_config(out: Path, quick: bool, steps: int | None, seed: int,
                layout: str = "paper") -> tuple[CollectConfig, TrainConfig]:
    collect_cfg = CollectConfig(episodes=60 if quick else 200, seed=seed)
    train_cfg = TrainConfig.from_yaml("demo")
    train_cfg.model.layout = layout
    train_cfg.data.distinct_queries = layout == "cached"  # what the cached layout's query copies allow
    train_cfg.steps = steps or (150 if quick else train_cfg.steps)
    train_cfg.data.root, train_cfg.out_dir, train_cfg.seed = str(out / "data"), str(out / "run"), seed
    train_cfg.save_every, train_cfg.log_every = max(train_cfg.steps // 5, 1), 50
    return collect_cfg, train_cfg


def run_demo(out: str | Path = "runs/demo", quick: bool = False, steps: int | None = None, seed: int = 0,
             layout: str = "paper") -> int:
    out = Path(out)
    t_start = time.perf_counter()
    timings = {}
    collect_cfg, train_cfg = demo_config(out, quick, steps, seed, layout)

    print(f"[1/3] collecting {', '.join(FAMILIES)} ({collect_cfg.episodes} episodes per history) -> {out / 'data'}")
    t = time.perf_counter()
    rows = collect(",".join(f"{f}/*" for f in FAMILIES), out / "data", collect_cfg)
    timings["collect_s"] = time.perf_counter() - t
    for fam in FAMILIES:
        fr = [r for r in rows if r["task"].startswith(fam) and not r["skipped"]]
        if fr:
            norm = lambda k: np.mean([(r[k] - r["random_score"]) / (r["demonstrator_score"] - r["random_score"])  # noqa: E731
                                      for r in fr])
            print(f"      {fam}: {len(fr)} tasks, normalised return first tenth {norm('first_tenth'):.2f} -> "
                  f"last tenth {norm('last_tenth'):.2f}")

    print(f"[2/3] training the tiny model for {train_cfg.steps} steps on the training tasks")
    t = time.perf_counter()
    ckpt = train(train_cfg, resume=True)
    timings["train_s"] = time.perf_counter() - t

    print("[3/3] evaluating on held-out tasks")
    t = time.perf_counter()
    held = {f: [x.name for x in select_tasks(f"{f}/*", split="test")] for f in FAMILIES}
    tasks = [name for f in FAMILIES for name in held[f]]
    # Online gets 4x the seeds: its episodes 8-10 check sat inside its own CI at 5 seeds (0.79 [0.75, 0.84] on one
    # machine, 0.83 on another, same commit); 20 seeds cost about 100 s more.
    seeds, online_seeds, episodes = (2, 2, 4) if quick else (5, 20, 10)
    L = int(read_checkpoint_info(ckpt)[0]["model"]["context_len"])
    # another task's prompt: another held-out task of the family (the opposite goal, another system)
    jobs = condition_jobs(tasks, ("online", "own", "other"), prompt_size=L, episodes=3, seeds=seeds,
                          online_episodes=episodes, online_seeds=online_seeds, prompt_source="demonstrator")
    jobs += condition_jobs(tasks, ("empty",), prompt_size=0, episodes=3, seeds=seeds)
    run_jobs(ckpt, jobs, out / "eval", device="cpu", seed0=seed, progress=False)
    records = load_records(out / "eval", jobs)
    online, offline, wrong, empty = ([r for r in records if r["condition"] == c]
                                     for c in ("online", "own", "other", "empty"))
    timings["eval_s"] = time.perf_counter() - t
    timings["total_s"] = time.perf_counter() - t_start

    # ---------------------------------------------------------------------------------------- report
    pg_online = [r for r in online if r["family"] == "point-goal"]
    late = iqm_episode_range(pg_online, max(1, episodes - 2), episodes)
    first = iqm_episode_range(pg_online, 1, 1)
    table, checks, family_notes = [], {}, []
    for fam in FAMILIES:
        on = [r for r in online if r["family"] == fam]
        curve = aggregate(on).curve
        off = _per_run(offline, fam)
        wr = _per_run(wrong, fam)
        own_t, free_t = _task_means(offline, fam), _task_means(empty, fam)
        fails = [t for t in free_t if free_t[t] <= 0.0]  # the query alone does no better than random
        gain = float(np.mean([own_t[t] - free_t[t] for t in fails])) if fails else float("nan")
        table.append({"family": fam, "tasks": len(held[fam]), "online_ep1": curve[1].iqm,
                      f"online_ep{episodes - 2}-{episodes}": iqm_episode_range(on, episodes - 2, episodes).iqm,
                      "offline_prompted": off.iqm, "offline_wrong_prompt": wr.iqm, "drop": off.iqm - wr.iqm,
                      "offline_no_context": _per_run(empty, fam).iqm, "context_free_fails": len(fails),
                      "gain_where_it_fails": gain})
        checks[f"{fam}: offline prompted IQM >= {THRESHOLDS['offline']}"] = off.iqm >= THRESHOLDS["offline"]
        checks[f"{fam}: wrong-task prompt drops the score by >= {THRESHOLDS['wrong_prompt_drop']}"] = \
            off.iqm - wr.iqm >= THRESHOLDS["wrong_prompt_drop"]
        if fam == NEEDS_CONTEXT:
            # reported, not enforced: a property of the family more than of the model (measured: 3 of 8 at or
            # below random in one run and 2 of 8 in another, the others just above; query-alone IQM 0.01-0.02)
            family_notes.append(f"{fam}: the query alone scores at or below random on {len(fails)} of "
                                f"{len(free_t)} held-out tasks (IQM {table[-1]['offline_no_context']:.2f})")
            key = "context_gain_where_context_free_fails"
            checks[f"{fam}: own prompt - empty context >= {THRESHOLDS[key]} where the query alone fails"] = \
                bool(fails) and gain >= THRESHOLDS[key]
    checks[f"point-goal online: IQM of episodes {episodes - 2}-{episodes} >= {THRESHOLDS['online_late']}"] = \
        late.iqm >= THRESHOLDS["online_late"]
    checks[f"point-goal online: episodes {episodes - 2}-{episodes} >= episode 1 + {THRESHOLDS['online_gain']}"] = \
        late.iqm >= first.iqm + THRESHOLDS["online_gain"]

    print()
    cols = list(table[0])
    print_table(table, cols)
    print("\nnormalised IQM per online episode (held-out tasks, 95% stratified-bootstrap CI):")
    for fam in FAMILIES:
        curve = aggregate([r for r in online if r["family"] == fam]).curve
        print(f"  {fam:10s} " + " ".join(f"{e}:{c.iqm:.2f}" for e, c in curve.items()))
    print(f"\npoint-goal online: episode 1 IQM {first.iqm:.3f} [{first.low:.3f}, {first.high:.3f}], episodes "
          f"{episodes - 2}-{episodes} IQM {late.iqm:.3f} [{late.low:.3f}, {late.high:.3f}]")
    print("timings: " + ", ".join(f"{k} {v:.0f}" for k, v in timings.items()))
    for line in family_notes:
        print("  " + line)
    ok = all(checks.values())
    for k, v in checks.items():
        print(f"  [{'pass' if v else 'FAIL'}] {k}")

    res = {"thresholds": THRESHOLDS, "checks": checks, "table": table, "timings": timings, "quick": quick, "layout": layout,
           "family_notes": family_notes,
           "online": summarize(online, "online"), "offline": summarize(offline, "offline"),
           "offline_wrong_prompt": summarize(wrong, "offline"), "offline_no_context": summarize(empty, "offline"),
           "per_task": {t: {"own": v, "no_context": _task_means(empty, f).get(t)}
                        for f in FAMILIES for t, v in _task_means(offline, f).items()},
           "records": {"online": online, "offline": offline, "offline_wrong_prompt": wrong,
                       "offline_no_context": empty}}
    (out / "results.json").write_text(json.dumps(res, indent=1, default=float))
    _plots(out, online, offline, wrong)
    print(f"results: {out / 'results.json'}; plots: {out / 'online.png'}, {out / 'offline.png'}")
    if quick:
        print("--quick: a smoke run; thresholds are reported, not enforced")
        return 0
    return 0 if ok else 1


def _task_means(records, fam) -> dict[str, float]:
    return task_means(r for r in records if r["family"] == fam)


def _per_run(records, fam):
    """IQM over (task, seed) runs of the offline episodes' mean score for one family."""
    return iqm_ci(run_matrix([r for r in records if r["family"] == fam]))


def _plots(out: Path, online, offline, wrong) -> None:
    from .evaluation.plots import plot_offline, plot_online
    plot_online({f: aggregate(rs).curve for f, rs in group_records(online, "family").items()},
                out / "online.png", title="Held-out tasks, online from an empty context")
    curves = {}
    for label, recs in (("own prompt", offline), ("other task's prompt", wrong)):
        for f, rs in group_records(recs, "family").items():
            curves[f"{f}, {label}"] = {rs[0]["prompt_size"]: _per_run(rs, f)}
    plot_offline(curves, out / "offline.png", title="Held-out tasks, offline with a demonstrator prompt")
