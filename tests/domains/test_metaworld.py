"""Meta-World adapter: the catalogue and the missing-suite error run everywhere; episodes, the fixed hidden goal,
the demonstrator and a short collection run only where metaworld is installed."""
from __future__ import annotations

import sys

import numpy as np
import pytest

from flowdpt.errors import MissingExtraError
from flowdpt.tasks import get_task, select_tasks
from flowdpt.tasks.domains import metaworld as mwd

from conftest import assert_import_is_cheap


# ------------------------------------------------------------------------------------------ without the suite
def test_catalogue_ml45_split_and_v2_aliases():
    tasks = select_tasks("metaworld/*")
    assert len(tasks) == 50 and all(t.name.endswith("-v3") and t.runnable for t in tasks)
    assert sorted(t.short_name for t in tasks if t.split == "test") == \
        [f"{c}-v3" for c in ("bin-picking", "box-close", "door-lock", "door-unlock", "hand-insert")]
    for t in tasks:
        assert (t.obs_dim, t.action_dim, t.episode_length, t.group) == (39, 4, 100, "metaworld")
        assert t.reference is not None and t.reference["split"] == t.split  # the authors' row was kept
    # the authors' v2 names (bare and prefixed) resolve to the v3 task
    assert get_task("pick-place-v2").name == get_task("metaworld/pick-place-v2").name == "metaworld/pick-place-v3"
    assert get_task("pick-place-v2").reference["expert_score"] == 411
    ml1 = select_tasks("metaworld-ml1/*")
    assert len(ml1) == 45 and all(t.split == "test" and t.params["goal_set"] == "ml1-test" for t in ml1)


def test_missing_suite_raises_naming_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "metaworld", None)  # `import metaworld` now fails, installed or not
    monkeypatch.setitem(sys.modules, "metaworld.policies", None)
    with pytest.raises(MissingExtraError, match=r"flowdpt\[metaworld\]"):
        get_task("metaworld/reach-v3").make_env(0)


def test_import_is_cheap_and_suite_free():
    assert_import_is_cheap(["reach-v2", "aircraft_1"], ["metaworld", "controlgym", "mujoco"])


def test_goal_tables_held_out_goals_are_unused():
    try:
        tables = mwd.goal_tables()
    except MissingExtraError:
        pytest.skip("no shipped goal table and no metaworld to build one")
    assert set(tables["ml45"]) == {f"{c}-v3" for c in mwd.CLASSES}
    assert set(tables["ml1-test"]) == {f"{c}-v3" for c in mwd.CLASSES if c not in mwd.ML45_TEST}
    for name, held in tables["ml1-test"].items():
        used, held = np.asarray(tables["ml45"][name]), np.asarray(held)
        assert used.shape == held.shape == (50, used.shape[1])
        gap = np.abs(used[:, None, :] - held[None, :, :]).max(-1)
        assert gap.min() > 1e-6, name


# ------------------------------------------------------------------------------------------ with the suite
@pytest.fixture(scope="module")
def mw():
    return pytest.importorskip("metaworld")


def _rollout(env, policy, steps=None):
    obs, info = env.reset()
    first = obs
    out = []
    for t in range(steps or 10_000):
        obs, r, term, trunc, info = env.step(policy(obs))
        out.append((obs, r, term, trunc, info))
        if term or trunc:
            break
    return first, out


def test_episode_goal_hidden_and_fixed_across_resets(mw):
    task = get_task("metaworld/pick-place-v3")
    env = task.make_env(7)
    env.action_space.seed(0)
    first, steps = _rollout(env, lambda o: env.action_space.sample())
    assert first.dtype == np.float32 and first.shape == (39,) and env.observation_space.contains(first)
    assert len(steps) == 100 and steps[-1][3] and not any(s[2] for s in steps)  # truncated at 100, never terminated
    assert all(not s[3] for s in steps[:-1])
    assert all(np.all(s[0][-3:] == 0) for s in steps) and np.all(first[-3:] == 0)  # goal hidden
    assert all("success" in s[4] and "step_success" in s[4] for s in steps)
    goal = env.unwrapped.goal
    assert np.linalg.norm(goal) > 0
    for _ in range(2):  # same objects and goal on every reset: one goal per history
        again, _ = env.reset()
        np.testing.assert_array_equal(again, first)
        np.testing.assert_array_equal(env.unwrapped.goal, goal)
    env.close()
    other = task.make_env(8)  # another seed, another goal
    assert not np.allclose(other.unwrapped.goal, goal)
    pinned = task.replace(params={**task.params, "goal_index": 7}).make_env(12345)
    np.testing.assert_array_equal(pinned.unwrapped.goal, goal)


def test_demonstrator_sees_the_goal_and_succeeds(mw):
    task = get_task("reach-v3")
    env = task.make_env(3)
    demo = task.make_demonstrator(env)
    obs, _ = env.reset()
    demo.reset()
    assert np.all(obs[-3:] == 0)
    # the same hidden observation, but the env's true goal moved: the demonstrator's action follows the goal
    a1 = demo(obs)
    true_goal = env.unwrapped.goal
    env.unwrapped.base._target_pos = true_goal + np.array([0.1, 0.0, 0.0])
    a2 = demo(obs)
    env.unwrapped.base._target_pos = true_goal
    assert not np.allclose(a1, a2)
    _, steps = _rollout(env, demo)
    assert steps[-1][4]["success"] == 1.0  # sticky: solved at some step
    assert max(s[4]["step_success"] for s in steps) == 1.0


@pytest.mark.parametrize("name", ["pick-out-of-hole-v3", "handle-pull-v3"])
def test_fast_demonstrators_solve_within_the_episode(mw, name):
    """Our scripted policies replace the shipped ones that are too slow for 100 steps (these two: 0 % and 10 %
    with the shipped policy); they solve goals 0 and 1 well inside the episode, and the rest keep the shipped."""
    from flowdpt.tasks.domains._metaworld_policies import POLICIES
    assert name in POLICIES and "reach-v3" not in POLICIES
    task = get_task(f"metaworld/{name}")
    for k in (0, 1):
        env = task.replace(params={**task.params, "goal_index": k}).make_env(k)
        demo = task.make_demonstrator(env)
        assert demo.source == "flowdpt"
        _, steps = _rollout(env, demo)
        assert len(steps) == 100 and steps[-1][4]["success"] == 1.0
        first = next(t for t, s in enumerate(steps) if s[4]["step_success"])
        assert first < 85, (name, k, first)
        env.close()
    assert get_task("metaworld/reach-v3").make_demonstrator(get_task("metaworld/reach-v3").make_env(0)).source \
        == "metaworld"


def test_short_collection(mw, tmp_path):
    from flowdpt.collection.collect import CollectConfig, collect
    rows = collect("metaworld/reach-v3", tmp_path, CollectConfig(episodes=4, score_episodes=2, workers=1),
                   progress=False)
    assert len(rows) == 1 and rows[0]["transitions"] == 400
    assert rows[0]["demonstrator_score"] > rows[0]["random_score"]
    # success is recorded per episode next to the return, and for the score rollouts
    import json

    from flowdpt.collection.collect import task_dir
    from flowdpt.data.format import metadata_path
    meta = json.loads(metadata_path(task_dir(tmp_path, get_task("metaworld/reach-v3"))).read_text())
    (info,) = meta["files"].values()
    assert len(info["episode_success"]) == len(info["episode_returns"]) == 4
    assert set(info["episode_success"]) <= {0.0, 1.0} and info["episode_success"][-1] == 1.0  # eps = 0: the expert
    assert meta["demonstrator_success"] == 1.0 and 0.0 <= meta["random_success"] <= 1.0
