"""A task family flowdpt has never seen (examples/plugins/hidden_rotation.py), run as a user would run their own."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from flowdpt.tasks import families, get_task, load_plugins
from flowdpt.tasks.base import policy_episodes

from conftest import REPO

PLUGIN = REPO / "examples" / "plugins" / "hidden_rotation.py"
FAMILY = "hidden-rotation"


@pytest.fixture(scope="module")
def family():
    load_plugins([str(PLUGIN)])  # a file path, imported under its stem
    return [get_task(n) for n in families()[FAMILY]]


def _score(env, policy, episodes=10):
    return float(np.mean([e.ret for e in policy_episodes(env, policy, episodes, 0)]))


def test_hidden_rotation_tasks_cannot_be_named_from_the_query(family):
    """Every task sees the same states, but the demonstrator's action at a state differs from task to task,
    and another task's demonstrator does worse than random: only the history names the task."""
    assert len(family) == 24 and sum(t.split == "test" for t in family) == 8
    assert {(t.obs_dim, t.action_dim, t.group) for t in family} == {(4, 2, FAMILY)}
    a, b = get_task(f"{FAMILY}/angle-000.0"), get_task(f"{FAMILY}/angle-180.0")
    env_a, env_b = a.make_env(0), b.make_env(0)
    demo_a, demo_b = a.make_demonstrator(env_a), b.make_demonstrator(env_b)
    obs_a, _ = env_a.reset(seed=3)
    obs_b, _ = env_b.reset(seed=3)
    np.testing.assert_array_equal(obs_a, obs_b)  # the same start state ...
    assert np.abs(demo_a(obs_a) - demo_b(obs_b)).max() > 0.5  # ... wants opposite actions
    env_a.action_space.seed(0)
    own, other = _score(env_a, demo_a), _score(env_a, demo_b)
    rand = _score(env_a, lambda o: env_a.action_space.sample())
    assert own > rand + 10 and other < rand, (own, rand, other)


def test_a_plugin_family_goes_through_a_shipped_recipe_with_suites(run_cli, tmp_path):
    """`flowdpt --plugin FILE reproduce --recipe smoke --suites hidden-rotation`: the family is not skipped as
    "not installed", takes the default suite budget and the recipe's training, and is collected and trained."""
    plugin = tmp_path / "plug" / "hidden_rotation.py"  # a copy off sys.path: the path alone must do
    plugin.parent.mkdir()
    shutil.copy(PLUGIN, plugin)
    out = tmp_path / "run"
    p = run_cli(["--plugin", plugin, "reproduce", "--recipe", "smoke", "--suites", FAMILY, "--stage", "collect",
                 "--stage", "train", "--out", out, "--no-progress"], check=0, env_extra={"OMP_NUM_THREADS": "1"})
    assert "skipping suite" not in p.stdout
    assert f"collect {FAMILY} train: 16 tasks" in p.stdout and f"collect {FAMILY} test: 8 tasks" in p.stdout
    recipe = json.loads((out / "recipe.json").read_text())
    assert list(recipe["suites"]) == [FAMILY] and recipe["suites"][FAMILY]["train_episodes"] == 44
    cfg = json.loads((out / "train" / "train_config.json").read_text())
    assert cfg["data"]["tasks"] == f"{FAMILY}/*" and cfg["model"]["groups"] == {FAMILY: [4, 2]}
    assert cfg["steps"] == 30 and cfg["model"]["d_model"] == 64  # the smoke recipe's training, unchanged
    assert list((out / "train" / "checkpoints").iterdir())
    p = run_cli(["reproduce", "--recipe", "smoke", "--suites", ",", "--out", out], check=2)
    assert p.stderr.strip().splitlines() == ["flowdpt: error: --suites needs at least one suite name "
                                             "(comma-separated, e.g. --suites point-goal)"]


def test_a_family_alone_keeps_cpu_kinetix_settings_less_the_levers_of_its_suites():
    from flowdpt.experiments.recipe import Recipe
    kin = Recipe.load("cpu-kinetix")
    mine = kin.only_suites(FAMILY)
    assert mine.eval == kin.eval and list(mine.suites) == [FAMILY]
    # the training block is cpu-kinetix's, less its per-domain levers of the suites left out
    assert (mine.train.model, mine.train.optim, mine.train.steps) == (kin.train.model, kin.train.optim, kin.train.steps)
    keep = ("late_windows", "context_query", "independent_query", "distinct_queries", "weights", "obs_norm")
    assert all(getattr(mine.train.data, k) == getattr(kin.train.data, k) for k in keep)
    assert mine.train.data.domain_share is None and not mine.train.data.nearest_windows
