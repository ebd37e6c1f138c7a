"""Task catalog: the authors' table, lookup, missing suites, the plugin API and the built-in families."""
import json
import sys
import textwrap

import numpy as np
import pytest

from flowdpt import cli
from flowdpt.tasks.linear_lqr import LQRController
from flowdpt.errors import FlowDPTError, MissingExtraError, UnknownTaskError
from flowdpt.tasks import all_tasks, families, get_task, register_family, policy_episodes, select_tasks
from flowdpt.tasks import linear_lqr, point_goal


# ------------------------------------------------------------------------------------ the authors' table
def test_reference_table_255_tasks_36_groups():
    """The authors' table ships whole (suite adapters may re-group their tasks; the rows stay in .reference)."""
    ref = [t for t in all_tasks() if t.reference is not None]
    assert len(ref) == 255
    train = [t for t in ref if t.reference["split"] == "train"]
    test = [t for t in ref if t.reference["split"] == "test"]
    assert (len(train), len(test)) == (210, 45)
    train_groups = {t.reference["group"] for t in train}
    assert len(train_groups) == 36
    assert {t.reference["group"] for t in test} <= train_groups, "every test task must reuse a train group"
    per_domain = {}
    for t in ref:
        per_domain.setdefault(t.domain, [0, 0])[t.reference["split"] == "test"] += 1
    assert per_domain["mujoco"] == [11, 0] and per_domain["metaworld"] == [45, 5]
    assert per_domain["kinetix"] == [42, 6] and per_domain["sinergym"] == [22, 11]
    assert all(t.reference["expert_score"] is not None and t.reference["reward_scale"] is not None for t in ref)


def test_get_task_full_and_bare_name():
    full, bare = get_task("mujoco/Hopper-v4"), get_task("Hopper-v4")
    assert full is bare
    ref = full.reference
    assert (ref["group"], ref["split"], ref["reward_scale"], ref["episode_sparsity"]) == ("hopper_v4", "train", 0.1, 5)
    assert (ref["random_score"], ref["expert_score"]) == (21.7, 3246)
    assert (full.obs_dim, full.action_dim) == (11, 3)
    bare_sys = get_task("aircraft_1")  # another domain's bare name
    assert bare_sys is get_task("controlgym/aircraft_1")
    pg = get_task("point-goal/angle-009.0")
    assert (pg.domain, pg.group, pg.obs_dim, pg.action_dim, pg.episode_length) == ("point-goal", "point-goal", 2, 2, point_goal.EPISODE_LENGTH)
    lq = get_task("linear-lqr/sys-000")
    assert (lq.obs_dim, lq.action_dim) == (linear_lqr.STATE_DIM, linear_lqr.ACTION_DIM)
    assert (lq.obs_dim, lq.action_dim) != (pg.obs_dim, pg.action_dim) and lq.group != pg.group  # two groups


def test_unknown_task_suggests_close_names():
    with pytest.raises(UnknownTaskError) as e:
        get_task("Hoper-v4")
    assert "Hoper-v4" in str(e.value) and "did you mean" in str(e.value) and "'Hopper-v4'" in str(e.value)
    with pytest.raises(UnknownTaskError, match=r"point-goal/angle-009\.0"):
        select_tasks("point-goal/angle-009")


def test_reference_task_without_suite_names_the_extra():
    """Every catalogued task whose suite has no adapter here raises MissingExtraError naming its pip extra."""
    checked = set()
    for t in all_tasks():
        if t.reference is None or t.runnable or t.domain in checked:
            continue
        checked.add(t.domain)
        if t.extra:
            with pytest.raises(MissingExtraError, match=rf"pip install 'flowdpt\[{t.extra}\]'"):
                t.make_env()
            with pytest.raises(MissingExtraError, match=rf"flowdpt\[{t.extra}\]"):
                t.make_demonstrator(None)
        else:  # no pip route (Bi-DexHands): a clear metadata-only error
            with pytest.raises(FlowDPTError, match="catalogued for its metadata only"):
                t.make_env()
    assert {"humenv", "bidexhands"} <= checked, checked  # kinetix has its adapter: tests/domains/test_kinetix.py
    assert issubclass(MissingExtraError, ImportError)


def test_tasks_list_cli(capsys):
    assert cli.main(["tasks", "list", "--domain", "point-goal", "--split", "test", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert len(rows) == point_goal.N_TEST and all(r["split"] == "test" and r["runnable"] == "yes" for r in rows)
    assert cli.main(["tasks", "list", "--domain", "humenv"]) == 0
    out = capsys.readouterr().out
    assert "humenv/REWARD~move-ego-0-0" in out and "needs [humenv]" in out and out.rstrip().endswith("15 tasks")
    assert cli.main(["tasks", "list", "--domain", "linear-lqr", "--split", "train", "--json"]) == 0
    assert len(json.loads(capsys.readouterr().out)) == linear_lqr.N_TRAIN


# -------------------------------------------------------------------------------------------- plugins
PLUGIN = '''
"""A tiny task family registered from user code: a 1-D point that must reach a hidden target."""
import gymnasium as gym
import numpy as np
from flowdpt.tasks import register_family


class LineEnv(gym.Env):
    def __init__(self, target, seed=None):
        self.target = float(target)
        self.observation_space = gym.spaces.Box(-2.0, 2.0, (1,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self._np_random, _ = gym.utils.seeding.np_random(seed)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.t = 0.0, 0
        return np.array([self.x], np.float32), {}

    def step(self, a):
        self.x = float(np.clip(self.x + 0.5 * float(np.clip(a, -1, 1)[0]), -2, 2))
        self.t += 1
        return np.array([self.x], np.float32), -abs(self.x - self.target), False, self.t >= 8, {}


class Seeker:
    def __init__(self, env):
        self.env = env

    def reset(self):
        pass

    def __call__(self, obs):
        return np.clip([(self.env.unwrapped.target - obs[0]) / 0.5], -1, 1).astype(np.float32)


TASKS = [dict(name=f"t{i}", group="tiny-line", split="train" if i < 3 else "test", obs_dim=1, action_dim=1,
              episode_length=8, params={"target": (-1.5, 1.5, 0.5, -0.5)[i]}) for i in range(4)]
register_family("{family}", TASKS, lambda task, seed: LineEnv(task.params["target"], seed),
                lambda task, env: Seeker(env))
'''


@pytest.fixture(scope="module")
def plugin_module(tmp_path_factory):
    d = tmp_path_factory.mktemp("plugin")
    (d / "tiny_line_plugin.py").write_text(textwrap.dedent(PLUGIN).replace("{family}", "tiny-line"))
    return d, "tiny_line_plugin"


def test_register_family_in_process_and_duplicates(plugin_module):
    d, mod = plugin_module
    sys.path.insert(0, str(d))
    try:
        __import__(mod)
    finally:
        sys.path.remove(str(d))
    assert families()["tiny-line"] == [f"tiny-line/t{i}" for i in range(4)]
    t = get_task("tiny-line/t1")
    assert t.runnable and t.domain == "tiny-line" and t.group == "tiny-line" and t.split == "train"
    env = t.make_env(0)
    demo = t.make_demonstrator(env)
    obs, _ = env.reset()
    assert demo(obs).shape == (1,)
    with pytest.raises(FlowDPTError, match=r"tiny-line/t0.*registered already.*replace=True"):
        register_family("tiny-line", [dict(name="t0", group="g", split="train", obs_dim=1, action_dim=1,
                                           episode_length=8)])
    assert get_task("tiny-line/t0").group == "tiny-line"  # the failed registration changed nothing
    new = register_family("tiny-line", [dict(name="t0", group="tiny-line", split="train", obs_dim=1, action_dim=1,
                                             episode_length=8, params={"target": -1.5})],
                          t.make_env_fn, t.make_demonstrator_fn, replace=True)
    assert new[0].name == "tiny-line/t0" and get_task("tiny-line/t0") is new[0]
    with pytest.raises(FlowDPTError, match="split"):
        register_family("tiny-other", [dict(name="x", group="g", split="valid", obs_dim=1, action_dim=1,
                                            episode_length=8)])


def test_reference_task_and_unregister():
    """The public hooks suite adapters use instead of the registry's private tables."""
    from flowdpt.tasks import registry
    hopper = registry.reference_task("mujoco/Hopper-v4")
    assert hopper is get_task("mujoco/Hopper-v4") and hopper.reference["reward_scale"] == 0.1
    assert registry.reference_task("Hopper-v4") is None  # full names only: aliases are not resolved
    assert registry.reference_task("no-such-family/x") is None  # never raises
    # MetaWorld took the authors' v2 rows over under v3 names: the old row is gone, its name an alias
    assert registry.reference_task("metaworld/reach-v2") is None
    assert get_task("metaworld/reach-v2") is get_task("reach-v2") is registry.reference_task("metaworld/reach-v3")
    assert get_task("metaworld/reach-v3").reference is not None

    rows = [dict(name=f"u{i}", group="g", split="train", obs_dim=1, action_dim=1, episode_length=2,
                 aliases=(f"tiny-unreg-u{i}",)) for i in range(2)]
    u0, u1 = register_family("tiny-unreg", rows)
    assert registry.unregister(["tiny-unreg/u0"]) == [u0]
    assert registry.reference_task("tiny-unreg/u0") is None and families()["tiny-unreg"] == ["tiny-unreg/u1"]
    for gone in ("tiny-unreg/u0", "tiny-unreg-u0"):  # the name and the aliases that led to it
        with pytest.raises(UnknownTaskError):
            get_task(gone)
    with pytest.raises(UnknownTaskError, match=r"cannot unregister 'tiny-unreg/nope'.*full name"):
        registry.unregister(["tiny-unreg/u1", "tiny-unreg/nope"])
    assert get_task("tiny-unreg-u1") is u1  # a failed unregister removes nothing
    with pytest.raises(UnknownTaskError, match="aliases are not accepted"):
        registry.unregister(["tiny-unreg-u1"])
    assert registry.unregister(["tiny-unreg/u1"]) == [u1] and families()["tiny-unreg"] == []
    assert register_family("tiny-unreg", rows[:1])[0].name == "tiny-unreg/u0"  # the name is free again
    registry.unregister(["tiny-unreg/u0"])


def test_plugin_family_collects_through_the_cli(plugin_module, run_cli, tmp_path):
    d, mod = plugin_module
    out = tmp_path / "ds"
    env = {"PYTHONPATH": str(d)}
    p = run_cli(["--plugin", mod, "collect", "--tasks", "tiny-line/*", "--out", out, "--episodes", 30,
                 "--workers", 2, "--score-episodes", 5], env_extra=env, check=0)
    assert "collected 4 task(s)" in p.stdout
    p = run_cli(["data", "check", out, "--json"], env_extra=env, check=0)  # no plugin needed to read it
    rep = json.loads(p.stdout)
    assert rep["ok"] and rep["tasks"] == 4 and rep["groups"] == 1 and rep["transitions"] == 4 * 30 * 8
    assert sorted(r["split"] for r in rep["per_task"]) == ["test", "train", "train", "train"]
    # the same family through $FLOWDPT_PLUGINS, and without it the names are unknown
    p = run_cli(["tasks", "list", "--domain", "tiny-line", "--json"], env_extra={**env, "FLOWDPT_PLUGINS": mod},
                check=0)
    assert [r["task"] for r in json.loads(p.stdout)] == [f"tiny-line/t{i}" for i in range(4)]
    p = run_cli(["collect", "--tasks", "tiny-line/t0", "--out", tmp_path / "x"], check=2)
    assert "unknown task 'tiny-line/t0'" in p.stderr


def test_flowdpt_plugins_holds_for_the_python_api(tmp_path, monkeypatch):
    """$FLOWDPT_PLUGINS is imported on the registry's first use, so get_task/select_tasks see a plugin family
    without the CLI; a module that cannot be imported is one clear error."""
    from flowdpt.tasks import registry
    (tmp_path / "env_plugin_family.py").write_text(textwrap.dedent(PLUGIN).replace("{family}", "env-line"))
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "env_plugin_family", raising=False)
    for name, fresh in (("_TASKS", {}), ("_ALIASES", {}), ("_FAMILIES", {}), ("_loaded", False)):
        monkeypatch.setattr(registry, name, fresh)  # a fresh registry, restored after the test
    monkeypatch.setenv("FLOWDPT_PLUGINS", "env_plugin_family")
    assert get_task("env-line/t2").params["target"] == 0.5
    assert [t.name for t in select_tasks("env-line/*", split="test")] == ["env-line/t3"]
    assert get_task("Hopper-v4").domain == "mujoco"  # the authors' table is there too
    monkeypatch.setattr(registry, "_loaded", False)
    monkeypatch.setattr(registry, "_TASKS", {})
    monkeypatch.setenv("FLOWDPT_PLUGINS", "no_such_plugin_module")
    with pytest.raises(FlowDPTError, match="could not import plugin module 'no_such_plugin_module'"):
        get_task("Hopper-v4")
    monkeypatch.delitem(sys.modules, "env_plugin_family", raising=False)


# ------------------------------------------------------------------------------ the built-in families
def _rollout(env, policy, episodes=10, seed=0):
    return float(np.mean([e.ret for e in policy_episodes(env, policy, episodes, seed)]))


def _random_score(task, episodes=10):
    env = task.make_env(0)
    env.action_space.seed(0)
    return _rollout(env, lambda o: env.action_space.sample(), episodes)


def test_point_goal_needs_context():
    a, b = get_task("point-goal/angle-000.0"), get_task("point-goal/angle-180.0")
    env_a, env_b = a.make_env(0), b.make_env(0)
    demo_a, demo_b = a.make_demonstrator(env_a), b.make_demonstrator(env_b)
    own = _rollout(env_b, demo_b)
    cross = _rollout(env_b, demo_a)  # A's demonstrator (it knows A's goal) acting in B
    rand = _random_score(b)
    assert (own - rand) > 2.0
    assert (cross - rand) / (own - rand) < 0.2, (own, cross, rand)
    # the goal is hidden: the same seed and actions give the same observations in both tasks
    oa, _ = env_a.reset(seed=3)
    ob, _ = env_b.reset(seed=3)
    np.testing.assert_array_equal(oa, ob)
    for act in np.random.default_rng(0).uniform(-1, 1, (5, 2)):
        oa, ra, *_ = env_a.step(act)
        ob, rb, *_ = env_b.step(act)
        np.testing.assert_array_equal(oa, ob)


def test_linear_lqr_needs_context():
    a, b = get_task("linear-lqr/sys-000"), get_task("linear-lqr/sys-002")
    env_b = b.make_env(0)
    own = _rollout(env_b, b.make_demonstrator(env_b))
    A, B = linear_lqr.system(a.params["index"])
    Q, R = np.eye(linear_lqr.STATE_DIM), linear_lqr.R_COST * np.eye(linear_lqr.ACTION_DIM)
    ctrl_a = LQRController(A, B, Q, R)
    cross = _rollout(env_b, ctrl_a)  # A's LQR gain on B's state (the observation is the state)
    rand = _random_score(b)
    assert (cross - rand) / (own - rand) < 0.5, (own, cross, rand)
    # and the demonstrator is the LQR gain for the task's own (A, B)
    Ab, Bb = linear_lqr.system(b.params["index"])
    ctrl_b = LQRController(Ab, Bb, Q, R)
    assert _rollout(env_b, ctrl_b) == pytest.approx(own, rel=1e-6)
    # the systems really differ
    assert not np.allclose(linear_lqr.system(0)[1], linear_lqr.system(2)[1])


def test_linear_lqr_context_free_policies_fail_on_half_the_held_out_systems():
    """What makes the family need its context: a policy that ignores the task, here the optimal controller of a
    training system, scores at or below random on at least half of the held-out systems, for most such
    policies (measured over all 160: 84 % of them, a median of 6 of the 8 held-out systems)."""
    Q, R = np.eye(linear_lqr.STATE_DIM), linear_lqr.R_COST * np.eye(linear_lqr.ACTION_DIM)
    held = [t for t in select_tasks("linear-lqr/*") if t.split == "test"]
    policies = [LQRController(*linear_lqr.system(t.params["index"]), Q, R)
                for t in select_tasks("linear-lqr/*") if t.split == "train"][::8]  # 20 of the 160
    fails = np.zeros((len(held), len(policies)), bool)
    for i, task in enumerate(held):
        env = task.make_env(0)
        own, rand = _rollout(env, task.make_demonstrator(env), 5), _random_score(task, 5)
        assert own - rand > 100.0, (task.name, own, rand)
        fails[i] = [(_rollout(env, c, 5) - rand) / (own - rand) <= 0.0 for c in policies]
    per_policy = fails.mean(0)  # the share of held-out systems on which each context-free policy fails
    assert np.median(per_policy) >= 0.5 and (per_policy >= 0.5).mean() >= 0.6, per_policy


def test_point_goal_held_out_goals_lie_between_training_goals():
    tasks = select_tasks("point-goal/*")
    train = sorted(t.params["angle_deg"] for t in tasks if t.split == "train")
    test = sorted(t.params["angle_deg"] for t in tasks if t.split == "test")
    assert (len(train), len(test)) == (point_goal.N_TRAIN, point_goal.N_TEST)
    ring = train + [train[0] + 360.0]
    for ang in test:
        k = int(np.searchsorted(ring, ang))
        assert 0 < k < len(ring) and ring[k - 1] < ang < ring[k], f"test angle {ang} is not strictly between"
        assert ring[k] - ring[k - 1] == pytest.approx(360.0 / point_goal.N_TRAIN), "not two adjacent train angles"
    for t in tasks:  # the goal is where the angle says
        rad = np.radians(t.params["angle_deg"])
        np.testing.assert_allclose(t.params["goal"], [0.6 * np.cos(rad), 0.6 * np.sin(rad)], atol=1e-12)
    lqr = select_tasks("linear-lqr/*")
    assert sum(t.split == "train" for t in lqr) == linear_lqr.N_TRAIN and sum(t.split == "test" for t in lqr) == linear_lqr.N_TEST


def test_install_paths_agree():
    """README, CI and the error hints name one install path, with the same no-deps pins."""
    from pathlib import Path

    from flowdpt.tasks.domains import INSTALL_ALL
    root = Path(__file__).resolve().parents[1]
    ci = [ln for ln in (root / ".ci/run").read_text().splitlines() if "pytest" in ln]
    assert len(ci) == 1 and ci[0] in (root / "README.md").read_text(), "README's test command differs from .ci/run"
    pins = [ln.strip() for ln in (root / "requirements/no-deps.txt").read_text().splitlines()
            if ln.strip() and not ln.startswith("#")]
    assert pins and sorted(pins) == sorted(INSTALL_ALL.split("--no-deps ")[1].split()), "no-deps pins disagree"
