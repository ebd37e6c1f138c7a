"""CityLearn adapter: the catalogue and the missing-suite error run everywhere; the environment, the reward,
the LP demonstrator and collection run only where CityLearn 2.1.2 is installed (skipped otherwise)."""
from __future__ import annotations

import sys

import numpy as np
import pytest

from flowdpt.errors import MissingExtraError
from flowdpt.tasks import get_task, policy_episodes, select_tasks

from conftest import assert_import_is_cheap


# ------------------------------------------------------------------------------------------ without the suite
def test_catalogue_matches_reference_table():
    tasks = select_tasks("citylearn/*")
    assert len(tasks) == 24
    for t in tasks:
        idx = int(t.short_name[-2:])
        assert t.split == ("test" if idx >= 10 else "train")
        assert t.group == t.short_name[:12] and t.group in ("2022_phase_1", "2022_phase_2")
        assert t.params["simulation_start_time_step"] == idx * 730
        assert t.params["simulation_end_time_step"] == idx * 730 + 729
        assert t.obs_dim == 60 and t.action_dim == 5 and t.episode_length == 729
        assert t.reference is not None and t.reference["expert_score"] < 0
        assert t.reward_scale == t.reference["reward_scale"]
        assert t.runnable
    assert get_task("2022_phase_2_task_11").name == "citylearn/2022_phase_2_task_11"


def test_import_is_cheap_and_suite_free():
    assert_import_is_cheap(["citylearn/2022_phase_1_task_00"], ["citylearn", "gym", "highspy"])


def test_missing_suite_names_the_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "citylearn", None)
    monkeypatch.setitem(sys.modules, "citylearn.citylearn", None)
    with pytest.raises(MissingExtraError, match="citylearn==2.1.2"):
        get_task("citylearn/2022_phase_1_task_00").make_env(0)


# ------------------------------------------------------------------------------------------ with the suite
@pytest.fixture(scope="module")
def cl():
    return pytest.importorskip("citylearn.citylearn")


def _run(env, policy):
    (ep,) = policy_episodes(env, policy, 1, seed=0)
    return ep.ret, ep.steps


def test_env_api_and_reward(cl, no_network):
    env = get_task("citylearn/2022_phase_1_task_03").make_env(0)
    obs, info = env.reset(seed=0)
    assert obs.shape == (60,) and obs.dtype == np.float32
    assert env.action_space.shape == (5,)
    names = env.unwrapped.observation_names
    net = [i for i, n in enumerate(names) if n == "net_electricity_consumption"]
    price = [i for i, n in enumerate(names) if n == "electricity_pricing"]
    carbon = names.index("carbon_intensity")
    assert len(net) == len(price) == 5
    rng = np.random.default_rng(0)
    for _ in range(30):
        obs, r, term, trunc, _ = env.step(rng.uniform(env.action_space.low, env.action_space.high))
        imp = np.minimum(-obs[net].astype(np.float64), 0.0)
        expect = float(np.sum(imp * obs[price]) + np.sum(imp * obs[carbon]))
        assert r <= 0.0 and r == pytest.approx(expect, rel=1e-4, abs=1e-4)
        assert not term and not trunc


def test_lp_demonstrator_beats_reference_and_replans(cl, no_network):
    task = get_task("citylearn/2022_phase_1_task_08")
    env = task.make_env(0)
    zero, n = _run(env, lambda o: np.zeros(5, np.float32))
    demo = task.make_demonstrator(env)
    ret, n2 = _run(env, demo)
    assert n == n2 == task.episode_length
    assert ret >= task.reference["expert_score"] and ret > zero
    # off its own plan: random actions for a while, then the LP answers from the state it finds
    env.reset(seed=0)
    demo.reset()
    rng = np.random.default_rng(1)
    for _ in range(40):
        env.step(rng.uniform(env.action_space.low, env.action_space.high))
    a = demo(None)
    assert a.shape == (5,) and a.dtype == np.float32 and np.all(np.isfinite(a))
    assert np.all(a >= env.action_space.low) and np.all(a <= env.action_space.high)


def test_lp_backends_agree(cl):
    pytest.importorskip("highspy")
    from flowdpt.tasks.domains._citylearn_lp import BatteryLP, BatterySpec
    rng = np.random.default_rng(0)
    specs = [BatterySpec(6.4, 5.0, 0.91), BatterySpec(4.0, 3.0, 0.93)]
    base, weight = rng.normal(1.0, 2.0, (2, 12)), rng.uniform(0.2, 0.6, (2, 12))
    a = BatteryLP(specs, 12, backend="highspy")
    b = BatteryLP(specs, 12, backend="scipy")
    for e0 in ([0.0, 0.0], [6.0, 1.0], [3.2, 4.0]):
        lo, hi, cost, col_hi = a._update(np.array(e0), base, weight, np.array([6.4, 4.0]))
        xa, xb = a._solve_highs(lo, hi, cost, col_hi), b._solve_scipy(lo, hi, cost, col_hi)
        assert cost @ xa == pytest.approx(cost @ xb, rel=1e-6, abs=1e-6)


def test_collect_one_task(cl, no_network, tmp_path):
    from flowdpt.collection.collect import CollectConfig, collect
    from flowdpt.data.format import history_files, read_history
    rows = collect("citylearn/2022_phase_2_task_10", tmp_path, CollectConfig(episodes=2, score_episodes=1, workers=1),
                   progress=False)
    assert rows[0]["transitions"] == 2 * 729
    files = history_files(tmp_path / "citylearn" / "2022_phase_2_task_10")
    h = read_history(files[0])
    assert h["observation"].shape == (2 * 729, 60) and h["demonstrator_action"].shape == (2 * 729, 5)
    assert rows[0]["demonstrator_score"] > rows[0]["random_score"]
