"""Kinetix adapter: the 48-level catalogue, the cheap import and the missing-suite error run everywhere; the
environment, the shipped demonstrators, one collected history and a short PPO run need kinetix-env (skipped
otherwise). The step compiles once per level size and process (10-25 s on 2 cores), so the tests share one size."""
from __future__ import annotations

import json
import sys
import warnings

import numpy as np
import pytest

from flowdpt.errors import FlowDPTError, MissingExtraError
from flowdpt.tasks import get_task, policy_episodes, select_tasks
from flowdpt.tasks.domains import kinetix as kx

from conftest import assert_import_is_cheap

# REFERENCE.md 4.8: 9 s-levels, 20 m-levels, 19 l-levels; m-h1-car-left-v1 is commented out there
SIZES = {"s": 9, "m": 20, "l": 19}
TEST = {"s-h8-unicycle-balance-v1", "m-h14-thrustblock-v1", "m-arm-hard-v1", "l-hard-pinball-v1",
        "l-mjc-walker-v1", "l-hard-lunar-lander-v1"}


# ------------------------------------------------------------------------------------------ without the suite
def test_catalogue_matches_reference_table():
    tasks = select_tasks("kinetix/*")
    assert len(tasks) == 48
    for size, n in SIZES.items():
        group = [t for t in tasks if t.group == f"kinetix-{size}"]
        assert len(group) == n and all(t.obs_dim == kx.OBS_DIMS[size] for t in group)
    for t in tasks:
        assert t.split == ("test" if t.short_name in TEST else "train") == t.reference["split"], t.name
        assert t.group == t.reference["group"] and t.episode_sparsity == 2 and t.reward_scale == 1
        assert t.action_dim == 6 and t.episode_length == 256 and t.runnable and t.extra == "kinetix"
        assert t.params["level"] == kx.level_file(t.short_name)
        assert (t.params.get("unavailable") is None) == kx.has_demonstrator(t.short_name), t.name
    assert "kinetix/m-h1-car-left-v1" not in {t.name for t in tasks}
    assert get_task("l-hard-pinball-v1").params["level"] == "l/hard_pinball"  # not DOMAINS.md's "pinball_hard"
    with pytest.raises(FlowDPTError, match="not a Kinetix level name"):
        kx.level_file("x-thing-v1")


def test_tasks_list_shows_the_48_levels():
    from flowdpt.cli import main
    import io
    from contextlib import redirect_stdout
    buf = io.StringIO()
    with redirect_stdout(buf):
        assert main(["tasks", "list", "--domain", "kinetix"]) == 0
    rows = [line for line in buf.getvalue().splitlines() if line.startswith("kinetix/")]
    assert len(rows) == 48


def test_import_is_cheap_and_jax_free():
    assert_import_is_cheap(["kinetix/s-h0-weak-thrust-v1"], ["jax", "kinetix", "flax"])


def test_missing_suite_names_the_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "kinetix", None)
    monkeypatch.setitem(sys.modules, "kinetix.environment", None)
    with pytest.raises(MissingExtraError, match=r"flowdpt\[kinetix\].*--no-deps kinetix-env==3.0.2"):
        get_task("kinetix/s-h0-weak-thrust-v1").make_env(0)


def test_demonstrators_train_routes_kinetix_to_ppo_and_refuses_other_algos(capsys):
    from flowdpt.cli import main
    assert main(["demonstrators", "train", "--env", "kinetix/s-h0-weak-thrust-v1", "--algo", "sac"]) == 2
    assert "Kinetix demonstrators are trained with PPO in JAX, not 'sac'" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------ with the suite
@pytest.fixture(scope="module")
def suite():
    pytest.importorskip("kinetix")
    pytest.importorskip("jax")


SHIPPED = sorted(t.name for t in select_tasks("kinetix/*") if kx.has_demonstrator(t.short_name))
# the env tests use s-levels only: one compile of one size (10-25 s each on 2 cores)
SHIPPED_S = [n for n in SHIPPED if n.startswith("kinetix/s-")]


def test_every_catalogued_level_file_ships_in_the_wheel(suite):
    available = set(kx.available_levels())
    assert {t.params["level"] for t in select_tasks("kinetix/*")} <= available


def test_a_missing_level_raises_naming_it_and_the_close_one(suite):
    with pytest.raises(FlowDPTError, match=r"'l/pinball_hard' is not in the installed kinetix-env.*'l/hard_pinball'"):
        kx.KinetixTaskEnv("l/pinball_hard")


def test_ppo_refuses_a_task_that_is_not_kinetix(suite, tmp_path):
    from flowdpt.demonstrators.ppo_jax import train_kinetix_demonstrator
    with pytest.raises(FlowDPTError, match="'point-goal/angle-000.0' is not a Kinetix task"):
        train_kinetix_demonstrator("point-goal/angle-000.0", tmp_path)


def test_env_steps_through_an_episode_to_kinetix_end(suite, no_network):
    env = get_task("kinetix/s-h0-weak-thrust-v1").make_env(0)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (140,) and obs.dtype == np.float32 and env.observation_space.contains(obs)
    assert env.action_space.shape == (6,) and np.all(env.action_space.low == -1)
    again, _ = env.reset(seed=5)
    np.testing.assert_array_equal(obs, again)  # a level starts from the same state every episode
    # thrust off, motors still: the ball falls onto the red floor, -1, terminated (not truncated)
    total, steps, term, trunc, info = 0.0, 0, False, False, {}
    while not (term or trunc):
        obs, r, term, trunc, info = env.step(np.zeros(6, np.float32))
        total, steps = total + r, steps + 1
    assert term and not trunc and total == -1.0 and info == {"success": 0.0} and steps < 256
    with pytest.raises(FlowDPTError, match="step"):
        kx.KinetixTaskEnv("s/h0_weak_thrust").step(np.zeros(6))


def test_check_env_passes_and_a_seeded_run_repeats(suite, no_network):
    """Kinetix's row of tests/domains/test_env_checks.py, here so that JAX starts after the other suites' tests
    (and the step it compiles is the one the tests above use)."""
    from envcheck import check_task_env
    res = check_task_env("kinetix/s-h0-weak-thrust-v1", steps=50)
    assert res.api == "ok", res.api
    assert res.deterministic, f"a seeded run did not repeat ({res.difference})"


@pytest.mark.parametrize("name", SHIPPED_S[:1])
def test_shipped_demonstrator_loads_and_solves_its_level(suite, name):
    task = get_task(name)
    env = task.make_env(0)
    (ep,) = policy_episodes(env, task.make_demonstrator(env), 1, seed=0)
    assert ep.ret == 1.0 and ep.info["success"] == 1.0 and ep.steps < 256
    assert task.demonstrator_score >= 0.8 * task.reference["expert_score"]


def test_every_shipped_demonstrator_has_its_measured_scores(suite):
    scores = kx.measured_scores()
    for name in SHIPPED:
        s = scores[name]
        ref = get_task(name).reference
        assert (s["demonstrator_score"] - ref["random_score"]) / (ref["expert_score"] - ref["random_score"]) >= 0.8


def test_level_without_a_demonstrator_says_how_to_train_one(suite):
    missing = [t for t in select_tasks("kinetix/*") if not kx.has_demonstrator(t.short_name)]
    if not missing:
        pytest.skip("every level has a demonstrator")
    t = missing[0]
    with pytest.raises(FlowDPTError, match=rf"flowdpt demonstrators train --env {t.name}"):
        t.make_demonstrator(None)


def test_collect_skips_levels_without_demonstrators_one_line_each(suite, tmp_path):
    from flowdpt.collection import collect
    glob = "kinetix/l-mjc-walker*"  # walker-easy and walker (a test task): no demonstrator shipped yet
    tasks = select_tasks(glob)
    if any(kx.has_demonstrator(t.short_name) for t in tasks):
        pytest.skip(f"{glob} has a demonstrator now: the glob would collect it")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert collect(glob, tmp_path, progress=False) == []
    lines = [str(w.message) for w in caught if "skipping kinetix/" in str(w.message)]
    assert len(lines) == len(tasks) == 2
    assert all("flowdpt demonstrators train --env kinetix/l-mjc-walker" in s for s in lines)


@pytest.mark.parametrize("name", SHIPPED_S[:1])
def test_one_history_collects_rising_and_checks(suite, tmp_path, name):
    from flowdpt.collection import CollectConfig, collect
    from flowdpt.data.check import check_dataset
    (row,) = collect(name, tmp_path, CollectConfig(episodes=30, score_episodes=2, workers=1), progress=False)
    assert row["last_tenth"] > row["first_tenth"]
    report = check_dataset(tmp_path)
    assert report["ok"], report["errors"]
    meta = json.loads(next((tmp_path / "kinetix").glob("*/*.json")).read_text())
    assert meta["group_name"] == "kinetix-s" and meta["observation_shape"] == {"proprio": [140]}


def test_ppo_trains_exports_and_resumes(suite, tmp_path):
    from flowdpt.tasks.actor import NumpyActor
    from flowdpt.demonstrators.ppo_jax import PPOConfig, train_kinetix_demonstrator
    cfg = PPOConfig(steps=2 * 8 * 16, num_envs=8, num_steps=16, minibatches=2, epochs=1, hidden=16, eval_every=1)
    path = train_kinetix_demonstrator("kinetix/s-h0-weak-thrust-v1", tmp_path, cfg=cfg, progress=False)
    log = json.loads((tmp_path / "train_log.json").read_text())
    assert log["updates"] == 2 and len(log["evals"]) == 2 and log["stopped"] == "budget"
    actor = NumpyActor.load(path)
    assert actor.obs_dim == 140 and actor.info["algo"] == "ppo-jax"
    env = get_task("kinetix/s-h0-weak-thrust-v1").make_env(0)
    (ep,) = policy_episodes(env, actor, 1, seed=0)
    assert ep.ret == log["best"]["return"]  # the numpy export plays the level as the JAX actor did
    cfg.steps = 3 * 8 * 16
    train_kinetix_demonstrator("kinetix/s-h0-weak-thrust-v1", tmp_path, cfg=cfg, resume=True, progress=False)
    log = json.loads((tmp_path / "train_log.json").read_text())
    assert log["updates"] == 3 and [e["updates"] for e in log["evals"]] == [1, 2, 3]
