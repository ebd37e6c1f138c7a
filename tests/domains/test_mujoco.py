"""MuJoCo adapter: catalogue everywhere; environments, physics variants, shipped demonstrators and a short
collection where gymnasium[mujoco] is installed; the actor export where Stable-Baselines3 is too. No training."""
from __future__ import annotations

import json

import numpy as np
import pytest

from flowdpt.tasks.actor import NumpyActor
from flowdpt.errors import FlowDPTError
from flowdpt.tasks import get_task, select_tasks
from flowdpt.tasks.domains import mujoco as mjd


# ------------------------------------------------------------------------------------------ without the suite
def test_catalogue_versions_variants_and_reference():
    tasks = select_tasks("mujoco/*")
    base4 = [t for t in tasks if t.short_name.endswith("-v4")]
    base5 = [t for t in tasks if t.short_name.endswith("-v5")]
    variants = [t for t in tasks if t.split == "test"]
    n_variants = 4 * 11 - sum(len(v) for v in mjd.NO_OP_VARIANTS.values())
    assert len(base4) == len(base5) == 11 and len(variants) == n_variants and len(tasks) == 22 + n_variants
    for t in base4:  # the default version keeps the authors' name, group, dims and reference scores
        assert t.reference is not None and t.group == t.reference["group"] and t.split == "train"
        assert get_task(t.short_name).name == t.name
    assert get_task("Hopper-v4").reference["expert_score"] == 3246
    for t in variants:  # held out, in the base task's group
        base = get_task(t.params["env_id"])
        assert t.group == base.group and t.params["physics"] and t.obs_dim == base.obs_dim
    assert get_task("mujoco/Reacher-v5").obs_dim == 10 and get_task("mujoco/Reacher-v4").obs_dim == 11


def test_pusher_v4_says_to_use_v5():
    with pytest.raises(FlowDPTError, match="Pusher-v5"):
        get_task("mujoco/Pusher-v4").make_env(0)


# --------------------------------------------------------------------------------------------- with the suite
@pytest.fixture(scope="module")
def mj():
    pytest.importorskip("mujoco")
    pytest.importorskip("gymnasium.envs.mujoco")


def test_every_task_builds_with_the_catalogued_shapes(mj):
    for t in select_tasks("mujoco/*"):
        if t.params["env_id"] in mjd.NOT_RUNNABLE:
            continue
        env = t.make_env(0)
        obs, _ = env.reset(seed=0)
        assert obs.shape == (t.obs_dim,) and env.action_space.shape == (t.action_dim,), t.name
        assert env.spec.max_episode_steps == t.episode_length, t.name
        env.close()


def _rollout(task_name: str, steps: int = 200) -> tuple[float, np.ndarray]:
    """Return and observations of one fixed action sequence (resetting where an episode ends)."""
    env = get_task(task_name).make_env(0)
    rng = np.random.default_rng(0)
    actions = rng.uniform(env.action_space.low, env.action_space.high, (steps, env.action_space.shape[0]))
    obs, _ = env.reset(seed=0)
    total, seen = 0.0, [obs]
    for a in actions:
        obs, r, term, trunc, _ = env.step(a)
        total += r
        seen.append(obs)
        if term or trunc:
            obs, _ = env.reset(seed=0)
    return total, np.stack(seen)


@pytest.mark.parametrize("env", ["HalfCheetah-v4", "Hopper-v4"])
def test_variants_change_the_returns_and_persist(mj, env):
    base, _ = _rollout(f"mujoco/{env}")
    assert _rollout(f"mujoco/{env}")[0] == base  # deterministic given the seed
    for v in mjd.VARIANTS:
        assert abs(_rollout(f"mujoco/{env}-{v}")[0] - base) > 1e-3, f"{env}-{v}: same return as the base"
    e = get_task(f"mujoco/{env}-gravity-1.1x").make_env(0)
    for _ in range(2):
        e.reset()
        assert e.unwrapped.model.opt.gravity[2] == pytest.approx(-9.81 * 1.1)  # survives reset
    e = get_task(f"mujoco/{env}-viscosity-0.05").make_env(0)
    e.reset()
    assert e.unwrapped.model.opt.viscosity == pytest.approx(0.05)


def test_every_variant_changes_the_trajectory(mj):
    bases = {}
    for t in select_tasks("mujoco/*", split="test"):
        env_id = t.params["env_id"]
        if env_id not in bases:
            bases[env_id] = _rollout(f"mujoco/{env_id}", 100)[1]
        obs = _rollout(t.name, 100)[1]
        assert obs.shape == bases[env_id].shape and not np.allclose(obs, bases[env_id], atol=1e-9), t.name


def _shipped() -> list[str]:
    return sorted(e for e in mjd.ENVS for v in ("4",) if mjd.actor_resource(f"{e}-v{v}").is_file())


def test_shipped_demonstrators_beat_random(mj):
    shipped = _shipped()
    if not shipped:
        pytest.skip("no MuJoCo demonstrator shipped yet")
    for env in shipped:
        task = get_task(f"mujoco/{env}-v4")
        e = task.make_env(0)
        demo = task.make_demonstrator(e)
        assert isinstance(demo, NumpyActor) and demo.info["env_id"] == f"{env}-v4"
        obs, _ = e.reset(seed=1)
        total, rand, done, n = 0.0, 0.0, False, 0
        while not done and n < 300:  # a short prefix keeps the test cheap
            obs, r, term, trunc, _ = e.step(demo(obs))
            total, done, n = total + r, term or trunc, n + 1
        e.reset(seed=1)
        for _ in range(n):
            _, r, term, trunc, _ = e.step(e.action_space.sample())
            rand += r
            if term or trunc:
                break
        assert total > rand, f"{env}: demonstrator {total:.1f} <= random {rand:.1f} over {n} steps"


def test_missing_demonstrator_says_how_to_train(mj, monkeypatch, tmp_path):
    monkeypatch.setattr(mjd, "actor_resource", lambda env_id: tmp_path / f"{env_id}.npz")  # an empty weights dir
    task = get_task("mujoco/Walker2d-v5")
    with pytest.raises(FlowDPTError, match="flowdpt demonstrators train --env Walker2d-v4"):
        task.make_demonstrator(task.make_env(0))


@pytest.mark.parametrize("env", ["Reacher", "InvertedDoublePendulum", "Ant", "Humanoid", "HumanoidStandup"])
def test_v4_observation_reproduces_gymnasium_v4(mj, env):
    e = get_task(f"mujoco/{env}-v4").make_env(3)
    obs, _ = e.reset(seed=3)
    for _ in range(5):
        np.testing.assert_allclose(mjd.v4_observation(env, e.unwrapped.data), obs, rtol=0, atol=1e-12)
        obs, *_ = e.step(e.action_space.sample())


def test_v5_tasks_with_another_layout_use_the_v4_actor_on_the_v4_view(mj):
    v4, v5 = get_task("mujoco/Reacher-v4"), get_task("mujoco/Reacher-v5")
    e4, e5 = v4.make_env(0), v5.make_env(0)
    d4, d5 = v4.make_demonstrator(e4), v5.make_demonstrator(e5)
    assert isinstance(d5, mjd.V4View) and isinstance(d4, NumpyActor)
    obs4, _ = e4.reset(seed=2)
    obs5, _ = e5.reset(seed=2)
    assert obs5.shape == (10,) and obs4.shape == (11,)
    e5.unwrapped.set_state(e4.unwrapped.data.qpos.copy(), e4.unwrapped.data.qvel.copy())
    np.testing.assert_allclose(d5(obs5), d4(obs4), atol=1e-6)


def test_a_glob_skips_pusher_v4_but_naming_it_raises(mj, tmp_path):
    from flowdpt.collection import CollectConfig, collect
    cfg = CollectConfig(episodes=2, score_episodes=1, workers=1)
    with pytest.warns(UserWarning, match="skipping mujoco/Pusher-v4: .*mujoco<3"):
        rows = collect("mujoco/Pusher-v[45]", tmp_path, cfg, progress=False)
    assert [r["task"] for r in rows] == ["mujoco/Pusher-v5"]
    with pytest.raises(FlowDPTError, match="Pusher-v5"):
        collect("mujoco/Pusher-v4", tmp_path, cfg, progress=False)


def test_short_collection(mj, tmp_path):
    shipped = [e for e in _shipped() if mjd.ENVS[e][3] <= 1000]
    if "Reacher" not in shipped:
        pytest.skip("the Reacher demonstrator is not shipped")
    from flowdpt.collection import CollectConfig, collect
    from flowdpt.data.check import check_dataset
    rows = collect("mujoco/Reacher-v4", tmp_path, CollectConfig(episodes=6, score_episodes=2, workers=1),
                   progress=False)
    assert rows[0]["transitions"] == 300 and rows[0]["last_tenth"] > rows[0]["first_tenth"]
    assert check_dataset(tmp_path)["ok"]


# -------------------------------------------------------------------------------- actor export (needs SB3)
@pytest.mark.parametrize("algo", ["sac", "ppo"])
def test_exported_actor_matches_sb3(mj, algo):
    sb3 = pytest.importorskip("stable_baselines3")
    import gymnasium as gym

    from flowdpt.demonstrators.train import export_actor
    env = gym.make("Hopper-v4")
    model = {"sac": sb3.SAC, "ppo": sb3.PPO}[algo]("MlpPolicy", env, seed=0, device="cpu")  # untrained: no learning
    actor = NumpyActor(export_actor(model, env.action_space))
    obs = np.stack([env.reset(seed=s)[0] for s in range(8)]) * np.linspace(0.5, 3.0, 8)[:, None]
    want, _ = model.predict(obs, deterministic=True)
    got = np.stack([actor(o) for o in obs])
    np.testing.assert_allclose(got, want, atol=1e-5)
    with pytest.raises(FlowDPTError, match="size 11"):
        actor(np.zeros(5))


def test_exported_actor_applies_the_observation_normaliser(mj):
    sb3 = pytest.importorskip("stable_baselines3")
    import gymnasium as gym
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    from flowdpt.demonstrators.train import export_actor
    vec = VecNormalize(DummyVecEnv([lambda: gym.make("Swimmer-v4")]), gamma=0.9999)
    vec.reset()
    for _ in range(50):  # moves the running statistics away from (0, 1)
        vec.step(np.array([vec.action_space.sample()]))
    model = sb3.PPO("MlpPolicy", vec, seed=0, device="cpu")
    actor = NumpyActor(export_actor(model, vec.action_space, vec.obs_rms, vec.clip_obs))
    raw = np.stack([gym.make("Swimmer-v4").reset(seed=s)[0] for s in range(4)]) * 3.0
    want, _ = model.predict(vec.normalize_obs(raw), deterministic=True)
    np.testing.assert_allclose(np.stack([actor(o) for o in raw]), want, atol=1e-5)


def test_scores_file_matches_catalog():
    scores = mjd.measured_scores()
    for name, s in scores.items():
        t = get_task(name)
        assert t.random_score == s["random_score"] and t.demonstrator_score == s.get("demonstrator_score")
    json.dumps(scores)  # plain JSON
