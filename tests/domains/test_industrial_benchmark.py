"""Industrial Benchmark adapter: the catalogue and the missing-suite error run everywhere; the environment,
its private seeding, the shipped PPO demonstrator and collection run only where the suite is installed."""
from __future__ import annotations

import sys

import numpy as np
import pytest

from flowdpt.errors import MissingExtraError
from flowdpt.tasks import get_task, policy_episodes, select_tasks

from conftest import assert_import_is_cheap


# ------------------------------------------------------------------------------------------ without the suite
def test_catalogue_matches_reference_table():
    tasks = select_tasks("industrial_benchmark/*")
    assert len(tasks) == 21
    for t in tasks:
        p = t.params["setpoint"]
        assert t.short_name == f"industrial-benchmark-{p}-v1"
        assert t.split == ("train" if p <= 75 else "test")
        assert t.obs_dim == 6 and t.action_dim == 3 and t.episode_length == 250
        assert t.group == "industrial_benchmark_overall" and t.reference["expert_score"] < 0
    assert sorted(t.params["setpoint"] for t in tasks) == list(range(0, 101, 5))


def test_import_is_cheap_and_suite_free():
    assert_import_is_cheap(["industrial-benchmark-40-v1"], ["industrial_benchmark_python", "stable_baselines3"])


def test_weights_are_small_package_data():
    from flowdpt.tasks.domains._ib_policy import default_policy_path
    p = default_policy_path()
    assert p.is_file()
    assert len(p.read_bytes()) < 200_000


def test_missing_suite_names_the_extra(monkeypatch):
    from flowdpt.tasks.domains import _ib_env
    monkeypatch.setattr(_ib_env, "_IDS_MODULE", None)
    monkeypatch.setitem(sys.modules, "industrial_benchmark_python", None)
    monkeypatch.setitem(sys.modules, "industrial_benchmark_python.IDS", None)
    with pytest.raises(MissingExtraError, match=r"flowdpt\[ib\]"):
        get_task("industrial_benchmark/industrial-benchmark-10-v1").make_env(0)


# ------------------------------------------------------------------------------------------ with the suite
@pytest.fixture(scope="module")
def ib():
    pytest.importorskip("scipy")
    return pytest.importorskip("industrial_benchmark_python.IDS")


def _episode(env, policy, seed):
    (ep,) = policy_episodes(env, policy, 1, seed)
    return ep.ret, ep.steps


def test_global_rng_untouched_and_per_env_seeding(ib, no_network):
    task = get_task("industrial_benchmark/industrial-benchmark-30-v1")
    np.random.seed(1234)
    before = np.random.get_state()
    a, b = task.make_env(7), task.make_env(7)
    da, db = task.make_demonstrator(a), task.make_demonstrator(b)
    oa, _ = a.reset(seed=3)
    ob, _ = b.reset(seed=3)
    ra = rb = 0.0
    for _ in range(60):  # interleaved: each env keeps its own stream
        oa, r1, *_ = a.step(da(oa))
        ob, r2, *_ = b.step(db(ob))
        ra, rb = ra + r1, rb + r2
    after = np.random.get_state()
    assert np.array_equal(before[1], after[1]) and before[2:] == after[2:]
    assert ra == rb
    c = task.make_env(7)
    c.reset(seed=4)
    assert _episode(c, lambda o: np.zeros(3, np.float32), seed=4)[0] != _episode(a, lambda o: np.zeros(3, np.float32), seed=3)[0]
    # numpy itself keeps its >= 1.24 surface: the np.float shim lives only in the simulator module
    if tuple(int(x) for x in np.__version__.split(".")[:2]) >= (1, 24):
        assert not hasattr(np, "float")


def test_env_api(ib):
    env = get_task("industrial_benchmark/industrial-benchmark-60-v1").make_env(0)
    obs, info = env.reset(seed=0)
    assert obs.shape == (6,) and obs.dtype == np.float32 and obs[0] == 60.0
    total, steps = 0.0, []
    for _ in range(250):
        _, r, term, trunc, _ = env.step(np.zeros(3, np.float32))
        total += r
        steps.append((term, trunc))
    assert steps[-1] == (False, True) and not any(t or u for t, u in steps[:-1])
    assert -10.0 < total / 250 < 0.0  # classic cost / 100: a few units per step


def test_demonstrator_is_good(ib, no_network):
    for p in (10, 90):
        task = get_task(f"industrial_benchmark/industrial-benchmark-{p}-v1")
        env = task.make_env(0)
        demo = task.make_demonstrator(env)
        rng = np.random.default_rng(0)
        ret = np.mean([_episode(env, demo, seed=s)[0] for s in range(2)])
        rand = np.mean([_episode(env, lambda o: rng.uniform(-1, 1, 3).astype(np.float32), seed=s)[0]
                        for s in range(2)])
        assert ret > rand + 0.5 * (task.reference["expert_score"] - task.reference["random_score"])
        assert ret >= 1.10 * task.reference["expert_score"]  # the 5 % bar: 10 episodes, score_table.py --suite ib


def test_collect_one_task(ib, no_network, tmp_path):
    from flowdpt.collection.collect import CollectConfig, collect
    from flowdpt.data.format import history_files, read_history
    rows = collect("industrial_benchmark/industrial-benchmark-45-v1", tmp_path,
                   CollectConfig(episodes=10, score_episodes=2, workers=1), progress=False)
    r = rows[0]
    assert r["transitions"] == 10 * 250
    assert r["last_tenth"] > r["first_tenth"] and r["demonstrator_score"] > r["random_score"]
    h = read_history(history_files(tmp_path / "industrial_benchmark" / "industrial-benchmark-45-v1")[0])
    assert h["observation"].shape == (2500, 6) and h["demonstrator_action"].shape == (2500, 3)
