"""Continuous Noise Distillation collection: schedules, what a history holds, scores, and resumption."""
import json
import os
import signal
import subprocess
import time

import h5py
import numpy as np
import pytest

from flowdpt.collection import CollectConfig, collect, collect_history, make_schedule, task_dir
from flowdpt.collection.schedules import SCHEDULES
from flowdpt.data.check import check_dataset
from flowdpt.data.format import metadata_path, read_history, write_history
from flowdpt.errors import FlowDPTError
from flowdpt.tasks import get_task, select_tasks

from conftest import REPO, cli_cmd, cli_env


# ------------------------------------------------------------------------------------------- schedules
@pytest.mark.parametrize("name,kw", [("power", {"p": 1.0}), ("power", {"p": 2.0}), ("power", {"p": 0.5}),
                                     ("linear", {}), ("exponential", {}), ("exponential", {"k": 2.0})])
def test_schedules_go_from_one_to_zero_monotonically(name, kw):
    s = make_schedule(name, **kw)
    for total in (2, 7, 200):
        v = np.array([s(n, total) for n in range(total)])
        assert v[0] == pytest.approx(1.0) and v[-1] == pytest.approx(0.0, abs=1e-12)
        assert np.all(np.diff(v) <= 1e-12), f"{name} is not monotone"
        assert np.all((v >= -1e-12) & (v <= 1 + 1e-12))
    if name == "power":
        assert s(50, 101) == pytest.approx(0.5 ** kw["p"])
    if name == "linear":
        assert s(25, 101) == pytest.approx(0.75)


def test_unknown_schedule_lists_choices():
    with pytest.raises(FlowDPTError) as e:
        make_schedule("cosine")
    msg = str(e.value)
    assert "cosine" in msg and all(n in msg for n in ("power", "linear", "exponential"))
    assert {"power", "linear", "exponential"} <= set(SCHEDULES)


@pytest.mark.parametrize("schedule", ["linear", "exponential", "power"])
def test_collect_history_with_each_schedule(schedule):
    """CollectConfig(schedule=...) with default kwargs works for every schedule and records its eps."""
    task = get_task("point-goal/angle-000.0")
    cfg = CollectConfig(episodes=6, schedule=schedule)
    h = collect_history(task, cfg)
    s = make_schedule(schedule, **({"p": 1.0} if schedule == "power" else {}))
    np.testing.assert_allclose(h["eps"], [s(n, 6) for n in range(6)])
    assert len(h["rewards"]) == 6 * task.episode_length
    h2 = collect_history(task, cfg)
    np.testing.assert_array_equal(h["actions"], h2["actions"])  # deterministic in (seed, task, index)


# --------------------------------------------------------------------------- the collected dataset (CLI)
def _episode_returns(h):
    starts = np.flatnonzero(h["step_num"] == 0)
    return np.add.reduceat(h["reward"].astype(np.float64), starts), starts


def test_collected_dataset_is_complete_and_checks(collected):
    rep = check_dataset(collected.root)
    assert rep["ok"], rep["errors"]
    assert rep["tasks"] == len(collected.tasks) == 5 and rep["groups"] == 2
    for name in collected.tasks:
        t = get_task(name)
        d = task_dir(collected.root, t)
        meta = json.loads(metadata_path(d).read_text())
        assert meta["complete"] is True and meta["task_name"] == name
        assert meta["group_name"] == t.group and meta["observation_shape"] == {"proprio": [t.obs_dim]}
        h = read_history(d / "history-000.h5")
        assert len(h["reward"]) == collected.episodes * t.episode_length == meta["transitions"]
        rets, starts = _episode_returns(h)
        assert len(starts) == collected.episodes
        np.testing.assert_allclose(meta["files"]["history-000.h5"]["episode_returns"], rets, rtol=1e-5, atol=1e-4)
        # statistics written to the metadata are those of the stored rows (ddof=1)
        np.testing.assert_allclose(meta["obs_mean"], h["observation"].astype(np.float64).mean(0), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(meta["obs_std"], h["observation"].astype(np.float64).std(0, ddof=1), rtol=1e-4)
        np.testing.assert_allclose(meta["acs_std"], h["action"].astype(np.float64).std(0, ddof=1), rtol=1e-4)


def test_returns_rise_from_random_to_demonstrator(collected):
    for name in collected.tasks:
        t = get_task(name)
        meta = json.loads(metadata_path(task_dir(collected.root, t)).read_text())
        rets, _ = _episode_returns(read_history(task_dir(collected.root, t) / "history-000.h5"))
        rand, demo = meta["random_score"], meta["demonstrator_score"]
        assert demo - rand > 1.0, (name, rand, demo)
        tenth = len(rets) // 10
        first = (rets[:tenth].mean() - rand) / (demo - rand)
        last = (rets[-tenth:].mean() - rand) / (demo - rand)
        print(f"{name}: random {rand:.2f} demonstrator {demo:.2f} first tenth {rets[:tenth].mean():.2f} "
              f"({first:.2f}) last tenth {rets[-tenth:].mean():.2f} ({last:.2f})")
        # point-goal is the acceptance family; LQR's quadratic cost already drops a lot when 8 % of the
        # action is the demonstrator's (eps ~ 0.92-1 in the first tenth of 50 episodes), so it gets more room
        assert first < (0.3 if name.startswith("point-goal/") else 0.45), (name, first)
        assert last > 0.7, (name, last)
    # the CLI prints the same two numbers per task
    header = collected.stdout.splitlines()[0]
    assert "first_tenth" in header and "last_tenth" in header
    assert all(n in collected.stdout for n in collected.tasks)


def test_scores_are_measured_by_rollouts(collected):
    """random_score / demonstrator_score in the metadata agree with our own rollouts of the two policies."""
    for name in ("point-goal/angle-000.0", "linear-lqr/sys-000"):
        t = get_task(name)
        meta = json.loads(metadata_path(task_dir(collected.root, t)).read_text())
        env = t.make_env(123)
        demo = t.make_demonstrator(env)
        env.action_space.seed(5)
        mine = {"random": [], "demonstrator": []}
        for kind in mine:
            for ep in range(30):
                obs, _ = env.reset(seed=1000 + ep)
                demo.reset()
                total, done = 0.0, False
                while not done:
                    a = demo(obs) if kind == "demonstrator" else env.action_space.sample()
                    obs, r, term, trunc, _ = env.step(a)
                    total, done = total + r, term or trunc
                mine[kind].append(total)
        span = meta["demonstrator_score"] - meta["random_score"]
        assert abs(np.mean(mine["random"]) - meta["random_score"]) < 0.25 * span
        assert abs(np.mean(mine["demonstrator"]) - meta["demonstrator_score"]) < 0.05 * span
        assert meta["expert_score"] == meta["demonstrator_score"]


def test_cnd_actions_and_relabelling_point_goal(collected):
    """Executed a = (1-eps)·demo(s) + eps·u with u in the action box; demo(s) stored for every visited s;
    the reward at t is the one received after the action at t."""
    t = get_task("point-goal/angle-009.0")
    d = task_dir(collected.root, t)
    meta = json.loads(metadata_path(d).read_text())
    eps = np.asarray(meta["files"]["history-000.h5"]["eps"])
    s = make_schedule("power", p=1.0)
    np.testing.assert_allclose(eps, [s(n, collected.episodes) for n in range(collected.episodes)])
    h = read_history(d / "history-000.h5")
    T = t.episode_length
    e = np.repeat(eps, T)[:, None]
    obs, act, demo, rew = (h[k].astype(np.float64) for k in ("observation", "action", "demonstrator_action", "reward"))
    assert np.all(np.abs(act - (1 - e) * demo) <= e + 1e-5), "action is not (1-eps)·demo + eps·u, u in [-1,1]"
    np.testing.assert_allclose(act[-T:], demo[-T:], atol=1e-6)  # eps = 0 in the last episode
    assert np.abs(act[:T] - demo[:T]).mean() > 0.3  # eps = 1 in the first: random
    # the demonstrator action is the goal seeker's for the stored observation
    goal, step = np.asarray(t.params["goal"]), t.params["step_size"]
    want = (goal - obs) / step
    want /= np.maximum(1.0, np.abs(want).max(1, keepdims=True))
    np.testing.assert_allclose(demo, want, atol=1e-5)
    # dynamics and reward alignment: obs[t+1] = clip(obs[t] + step·a[t]); r[t] = -min(|obs[t+1]-goal|, 0.2)
    same_ep = h["step_num"][1:] != 0
    nxt = np.clip(obs[:-1] + step * act[:-1], -1, 1)
    np.testing.assert_allclose(obs[1:][same_ep], nxt[same_ep], atol=1e-5)
    r_want = -np.minimum(np.linalg.norm(obs[1:] - goal, axis=1), t.params["reward_radius"])
    np.testing.assert_allclose(rew[:-1][same_ep], r_want[same_ep], atol=1e-5)


# ---------------------------------------------------------------------------------------- resumption
def _mtimes(root):
    return {str(p.relative_to(root)): p.stat().st_mtime_ns for p in root.rglob("*") if p.is_file()}


def test_kill_and_restart_yields_complete_dataset(tmp_path):
    out = tmp_path / "ds"
    pattern, episodes = "point-goal/angle-0*", 150
    names = [t.name for t in select_tasks(pattern)]
    assert len(names) == 15
    dirs = {n: task_dir(out, get_task(n)) for n in names}
    cmd = cli_cmd() + ["collect", "--tasks", pattern, "--out", str(out), "--episodes", str(episodes),
                       "--workers", "1", "--score-episodes", "10"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=str(REPO),
                            env=cli_env())
    try:
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline and proc.poll() is None:
            if any(metadata_path(d).exists() for d in dirs.values()):
                break
            time.sleep(0.005)
        assert proc.poll() is None, "collection ended before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    done_first = [n for n, d in dirs.items() if metadata_path(d).exists()]
    assert 1 <= len(done_first) < len(names), f"killed too late to be mid-run: {len(done_first)} complete"
    pending = [n for n in names if n not in done_first]
    # debris of an interrupted run: a half-written file, a truncated history with no JSON, and a stray
    # .partial even inside a complete task
    d1 = dirs[pending[-1]]
    d1.mkdir(parents=True, exist_ok=True)
    (d1 / "history-000.h5.partial").write_bytes(b"\x89HDF\r\n\x1a\n" + b"\0" * 100)
    d2 = dirs[pending[-2]]
    d2.mkdir(parents=True, exist_ok=True)
    (d2 / "history-000.h5").write_bytes(b"\x89HDF\r\n\x1a\n" + b"\0" * 500)
    (dirs[done_first[0]] / "history-000.h5.partial").write_bytes(b"junk")
    first_times = {n: (dirs[n] / "history-000.h5").stat().st_mtime_ns for n in done_first}
    first_meta = {n: metadata_path(dirs[n]).stat().st_mtime_ns for n in done_first}

    p = subprocess.run(cmd, capture_output=True, text=True, cwd=str(REPO), env=cli_env(), timeout=300)
    assert p.returncode == 0, p.stderr
    assert f"skipped {len(done_first)} complete task(s)" in p.stdout
    assert f"collected {len(pending)} task(s)" in p.stdout
    for n in done_first:  # not redone
        assert (dirs[n] / "history-000.h5").stat().st_mtime_ns == first_times[n], f"{n} was redone"
        assert metadata_path(dirs[n]).stat().st_mtime_ns == first_meta[n]
    assert not list(out.rglob("*.partial")), "a .partial file survived the restart"
    task_dirs = sorted({p.parent for p in out.rglob("*.h5")})
    assert task_dirs == sorted(dirs.values()), "every task exactly once, in its own directory"
    for n, d in dirs.items():
        assert [p.name for p in d.iterdir() if p.suffix == ".h5"] == ["history-000.h5"]
        meta = json.loads(metadata_path(d).read_text())
        assert meta["complete"] and meta["task_name"] == n
        with h5py.File(d / "history-000.h5", "r") as f:
            n_rows = sum(f[g]["reward"].shape[0] for g in f)
        assert n_rows == episodes * get_task(n).episode_length == meta["transitions"], f"{n}: truncated history"
    rep = check_dataset(out)
    assert rep["ok"], rep["errors"]
    assert rep["tasks"] == 15 and rep["episodes"] == 15 * episodes


def test_corrupt_or_mismatched_outputs_are_redone(tmp_path):
    out = tmp_path / "ds"
    cfg = CollectConfig(episodes=12, score_episodes=3, workers=1)
    pattern = "point-goal/angle-000.0,point-goal/angle-009.0"
    rows = collect(pattern, out, cfg, progress=False)
    assert [r["skipped"] for r in rows] == [False, False]
    a, b = (task_dir(out, get_task(n)) for n in pattern.split(","))
    ref_a, ref_b = read_history(a / "history-000.h5"), read_history(b / "history-000.h5")
    # a: truncated file and no JSON
    metadata_path(a).unlink()
    raw = (a / "history-000.h5").read_bytes()
    (a / "history-000.h5").write_bytes(raw[: len(raw) // 3])
    # b: JSON says complete, but the file was replaced by a shorter history
    write_history(b / "history-000.h5", ref_b["observation"][:100], ref_b["action"][:100], ref_b["reward"][:100],
                  ref_b["step_num"][:100], ref_b["demonstrator_action"][:100])
    assert json.loads(metadata_path(b).read_text())["complete"] is True
    rows = collect(pattern, out, cfg, progress=False)
    assert [r["skipped"] for r in rows] == [False, False], "damaged tasks must be redone, not skipped"
    for d, ref in ((a, ref_a), (b, ref_b)):
        h = read_history(d / "history-000.h5")
        for k in ref:
            np.testing.assert_array_equal(h[k], ref[k])  # redone deterministically, full length
    assert check_dataset(out)["ok"]
    rows = collect(pattern, out, cfg, progress=False)
    assert [r["skipped"] for r in rows] == [True, True]


def test_a_task_collected_with_other_settings_is_not_done_and_is_refused_with_its_setting(tmp_path):
    """A second collect with another episode count or seed must not count the old task as done (its history
    is not the one asked for), nor replace it silently: one line names the task and the setting."""
    out, name = tmp_path / "data", "point-goal/angle-000.0"
    d = task_dir(out, get_task(name))
    collect(name, out, CollectConfig(episodes=2, score_episodes=1, workers=1), progress=False)
    before = (d / "history-000.h5").read_bytes()
    rows = collect(name, out, CollectConfig(episodes=2, score_episodes=1, workers=3), progress=False)
    assert rows[0]["skipped"]  # workers decide no history: still done
    from flowdpt.collection.collect import is_complete
    for change, line in (({"episodes": 3}, "episodes: 2 -> 3"), ({"seed": 1}, "seed: 0 -> 1"),
                         ({"schedule": "linear"}, "schedule: power -> linear")):
        cfg = CollectConfig(**{"episodes": 2, "score_episodes": 1, "workers": 1, **change})
        assert not is_complete(d, cfg) and is_complete(d)
        with pytest.raises(FlowDPTError) as e:
            collect(name, out, cfg, progress=False)
        msg = str(e.value)
        assert "\n" not in msg and f"task {name} was collected with other settings" in msg and line in msg, msg
        assert (d / "history-000.h5").read_bytes() == before  # kept
    rows = collect(name, out, CollectConfig(episodes=3, score_episodes=1, workers=1), progress=False, overwrite=True)
    assert not rows[0]["skipped"] and json.loads(metadata_path(d).read_text())["collection"]["episodes"] == 3
    assert collect(name, out, CollectConfig(episodes=3, score_episodes=1, workers=1), progress=False)[0]["skipped"]


def test_a_lock_file_left_on_a_complete_task_is_removed_by_the_next_run(tmp_path):
    """A run killed after the task's JSON says complete but before it released its lock leaves the (unlocked)
    lock file in the task folder: the next run skips the task and removes it, so `data check` finds no extra
    file and the folder is what an uninterrupted run leaves."""
    from flowdpt.locks import LOCK_FILE
    out, name = tmp_path / "data", "point-goal/angle-000.0"
    cfg = CollectConfig(episodes=2, score_episodes=1, workers=1)
    collect(name, out, cfg, progress=False)
    d = task_dir(out, get_task(name))
    files = sorted(p.name for p in d.iterdir())
    (d / LOCK_FILE).write_text(json.dumps({"what": "flowdpt collect", "pid": 1}))
    assert collect(name, out, cfg, progress=False)[0]["skipped"]
    assert sorted(p.name for p in d.iterdir()) == files
