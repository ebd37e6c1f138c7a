"""``flowdpt.Agent`` on the tiny trained checkpoint: batched == unbatched with contexts of different lengths,
the terminal reward reaches the context, FIFO, offline prompts, and the error messages."""
from __future__ import annotations

import numpy as np
import pytest

from flowdpt import Agent
from flowdpt.errors import FlowDPTError, UnknownTaskError
from flowdpt.evaluation.rollout import run_episodes
from flowdpt.tasks import get_task

TASK = "point-goal/angle-004.5"   # held out: the agent must run on tasks it never trained on
LQR = "linear-lqr/sys-002"
LQR_OBS = get_task(LQR).obs_dim


@pytest.fixture(scope="module")
def ckpt(tiny_run):
    return tiny_run.ckpt


def test_load_and_basic_shapes(ckpt):
    agent = Agent.load(ckpt, device="cpu")
    assert agent.context_len == 32 and TASK in agent.tasks and LQR in agent.tasks
    agent.reset(TASK)
    a = agent.act(np.zeros(2, np.float32))
    assert a.shape == (2,) and np.all(np.isfinite(a))
    agent.observe([0.0])
    agent.reset(LQR, num_envs=4)
    a = agent.act(np.zeros((4, LQR_OBS), np.float32))
    assert a.shape == (4, 1)


# -------------------------------------------------------------------------------------- batched == alone
def test_batched_equals_unbatched_with_different_context_lengths(ckpt):
    """3 envs in one Agent with per-env seeds == 3 Agents with the matching single seeds, while ``active``
    masks make the envs step different numbers of times (contexts of different lengths, some full)."""
    E, T = 3, 45
    seeds = [11, 22, 33]
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(T, E, LQR_OBS)).astype(np.float32)
    rew = rng.normal(size=(T, E)).astype(np.float32)
    # env 0 steps every time (its context fills and goes FIFO), env 1 every other step, env 2 rarely
    active = np.stack([np.ones(T, bool), np.arange(T) % 2 == 0, np.arange(T) % 5 == 1], axis=1)
    batched = Agent.load(ckpt, device="cpu")
    batched.reset(LQR, num_envs=E, seeds=seeds)
    alone = [Agent.load(ckpt, device="cpu") for _ in range(E)]
    for i, a in enumerate(alone):
        a.reset(LQR, num_envs=1, seeds=[seeds[i]])
    lens_seen = set()
    for t in range(T):
        acts = batched.act(obs[t], active=active[t])
        batched.observe(rew[t])
        lens_seen.add(tuple(batched.ctx_len))
        for i in range(E):
            if active[t, i]:
                ai = alone[i].act(obs[t, i:i + 1])
                alone[i].observe(rew[t, i:i + 1])
                np.testing.assert_allclose(acts[i], ai[0], atol=1e-5, rtol=0, err_msg=f"step {t} env {i}")
            else:
                assert np.all(np.isnan(acts[i]))
    assert tuple(batched.ctx_len) == (32, 23, 9)
    assert any(len(set(x)) == 3 for x in lens_seen)  # three different lengths in one batch at some step
    for i in range(E):
        b, a = batched.context(i), alone[i].context(0)
        np.testing.assert_array_equal(b["observations"], a["observations"])
        np.testing.assert_array_equal(b["rewards"], a["rewards"])
        np.testing.assert_allclose(b["actions"], a["actions"], atol=1e-5, rtol=0)  # the actions just compared


def test_tasks_batched_in_one_reset_act_as_they_would_alone(ckpt):
    """Two tasks of one group in one reset (rows task-major), each with its own statistics, prompt and noise
    seeds, act as each task does alone, online and offline."""
    names = [n for n in Agent.load(ckpt, device="cpu").tasks if n.startswith("point-goal/")][:2]
    rng = np.random.default_rng(3)
    prompts = [{"observations": rng.normal(size=(7, 2)), "actions": rng.uniform(-1, 1, size=(7, 2)),
                "rewards": rng.normal(size=7)} for _ in names]
    for offline in (False, True):
        batched = Agent.load(ckpt, device="cpu")
        batched.reset(names, prompt=prompts if offline else None, num_envs=2, seeds=[1, 2, 3, 4])
        assert batched.row_tasks == [names[0]] * 2 + [names[1]] * 2
        assert not np.allclose(batched.obs_mean[0], batched.obs_mean[2])  # per-task statistics, per row
        alone = [Agent.load(ckpt, device="cpu") for _ in names]
        for k, (a, n) in enumerate(zip(alone, names)):
            a.reset(n, prompt=prompts[k] if offline else None, num_envs=2, seeds=[1 + 2 * k, 2 + 2 * k])
        for t in range(40):
            obs, rew = rng.normal(size=(4, 2)).astype(np.float32), rng.normal(size=4)
            acts = batched.act(obs)
            batched.observe(rew)
            for k, a in enumerate(alone):
                rows = slice(2 * k, 2 * k + 2)
                np.testing.assert_allclose(acts[rows], a.act(obs[rows]), atol=1e-5, rtol=0, err_msg=f"step {t}")
                a.observe(rew[rows])
        for k, a in enumerate(alone):
            for j in range(2):
                b, c = batched.context(2 * k + j), a.context(j)
                assert len(b["rewards"]) == (7 if offline else 32)
                np.testing.assert_allclose(b["observations"], c["observations"], atol=1e-6, rtol=0)
                np.testing.assert_array_equal(b["rewards"], c["rewards"])


def test_batched_reset_errors(ckpt):
    agent = Agent.load(ckpt, device="cpu")
    with pytest.raises(ValueError, match="share a group.*linear-lqr"):
        agent.reset([TASK, LQR])
    with pytest.raises(ValueError, match="1 prompts for 2 tasks"):
        agent.reset([TASK, "point-goal/angle-000.0"], prompt=[{"observations": np.zeros((1, 2)),
                                                                "actions": np.zeros((1, 2)), "rewards": [0.0]}])
    with pytest.raises(UnknownTaskError, match="nope"):
        agent.reset([TASK, "point-goal/nope"])


def test_a_new_task_of_a_known_group(ckpt):
    """add_task: with a known task's statistics the new task acts exactly like it; without, the group's pooled
    statistics are used; unknown groups, wrong dims and duplicate names are clear errors."""
    agent = Agent.load(ckpt, device="cpu")
    m = agent.metadata[LQR]
    agent.add_task("my/lqr-twin", m["group_name"], obs_mean=m["obs_mean"], obs_std=m["obs_std"],
                   reward_scale=m["reward_scale"])
    obs = np.random.default_rng(1).normal(size=(3, LQR_OBS)).astype(np.float32)
    acts = []
    for name in (LQR, "my/lqr-twin"):
        agent.reset(name, num_envs=3, seeds=[4, 5, 6])
        acts.append(agent.act(obs))
    np.testing.assert_array_equal(acts[0], acts[1])
    agent.add_task("my/lqr-new", m["group_name"])
    agent.reset("my/lqr-new")
    from flowdpt.data.catalog import pooled_stats
    members = [x for x in agent.metadata.values() if x["group_name"] == m["group_name"] and x.get("split") == "train"]
    gm, gs = pooled_stats([x["transitions"] for x in members], [x["obs_mean"] for x in members],
                          [x["obs_std"] for x in members])
    np.testing.assert_allclose(agent.obs_mean[0], gm, rtol=1e-6)
    np.testing.assert_allclose(agent.obs_std[0], gs + 1e-6, rtol=1e-6)
    assert np.all(np.isfinite(agent.act(obs[0])))
    with pytest.raises(UnknownTaskError, match="group 'linear-lq' is not in this checkpoint; did you mean"):
        agent.add_task("x", "linear-lq")
    with pytest.raises(ValueError, match="obs_mean .* shape \\(3,\\); group 'linear-lqr' has 2-dimensional"):
        agent.add_task("y", "linear-lqr", obs_mean=[0, 0, 0], obs_std=[1, 1, 1])
    with pytest.raises(ValueError, match="already in this checkpoint"):
        agent.add_task(LQR, "linear-lqr")


def test_seeds_matter_and_default_seeds_are_distinct(ckpt):
    agent = Agent.load(ckpt, device="cpu")
    agent.reset(TASK, num_envs=2)
    a = agent.act(np.zeros((2, 2), np.float32))
    assert np.abs(a[0] - a[1]).max() > 1e-4  # same observation, different per-env noise
    with pytest.raises(ValueError, match="seeds"):
        agent.reset(TASK, num_envs=2, seeds=[1])


# ----------------------------------------------------------------------------------- terminal reward, FIFO
def test_terminal_reward_reaches_the_context_and_context_grows_across_episodes(ckpt):
    task = get_task(TASK)
    agent = Agent.load(ckpt, device="cpu", seed=1)
    scale = agent.metadata[TASK]["reward_scale"]
    assert scale == task.reward_scale == 1.0 / task.params["reward_radius"]
    agent.reset(TASK)
    env = task.make_env(0)
    obs, _ = env.reset(seed=0)
    rewards, steps, episodes_done = [], 0, 0
    while episodes_done < 1 or steps < task.episode_length + 5:
        a = agent.act(obs)
        obs, r, term, trunc, _ = env.step(a)
        agent.observe([r], [term or trunc])
        rewards.append(r)
        steps += 1
        ctx = agent.context(0)
        assert len(ctx["rewards"]) == min(steps, agent.context_len)  # one more per step, across the boundary
        assert ctx["rewards"][-1] == pytest.approx(r * scale, rel=1e-6)  # including an episode's last step
        if term or trunc:
            episodes_done += 1
            assert steps == task.episode_length
            assert ctx["rewards"][-1] == pytest.approx(rewards[-1] * scale, rel=1e-6)
            obs, _ = env.reset()
    env.close()
    np.testing.assert_allclose(agent.context(0)["rewards"], np.float32(rewards) * np.float32(scale), rtol=1e-6)


def test_rollout_records_every_reward_of_every_episode(ckpt):
    """Through the evaluation loop: the context rewards (unscaled) sum to each episode's return."""
    task = get_task(TASK)
    agent = Agent.load(ckpt, device="cpu")
    returns = run_episodes(agent, task, episodes=1, seeds=2)
    for i in range(2):
        ctx = agent.context(i)
        assert len(ctx["rewards"]) == task.episode_length
        assert ctx["rewards"].sum() / task.reward_scale == pytest.approx(returns[i, 0], rel=1e-5, abs=1e-5)


def test_fifo_keeps_the_last_context_len_transitions(ckpt):
    agent = Agent.load(ckpt, device="cpu")
    L = agent.context_len
    agent.reset(LQR)
    m = agent.metadata[LQR]
    mean, std = np.float32(m["obs_mean"]), np.float32(m["obs_std"]) + np.float32(1e-6)
    rng = np.random.default_rng(3)
    hist_o, hist_a, hist_r = [], [], []
    for t in range(L + 13):
        o = rng.normal(size=LQR_OBS).astype(np.float32)
        a = agent.act(o)
        r = float(t)  # rewards tell the order
        agent.observe([r])
        hist_o.append((o - mean) / std)
        hist_a.append(a)
        hist_r.append(r * agent.reward_scale[0])  # per row: batched tasks may differ
    ctx = agent.context(0)
    assert len(ctx["rewards"]) == L
    np.testing.assert_allclose(ctx["rewards"], np.float32(hist_r[-L:]), rtol=1e-6)
    np.testing.assert_allclose(ctx["observations"], np.stack(hist_o[-L:]), rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(ctx["actions"], np.stack(hist_a[-L:]))


# ------------------------------------------------------------------------------------------------ offline
def test_offline_prompt_never_changes_the_context(ckpt):
    agent = Agent.load(ckpt, device="cpu")
    rng = np.random.default_rng(4)
    n = 10
    prompt = {"observations": rng.normal(size=(n, 2)), "actions": rng.uniform(-1, 1, (n, 2)),
              "rewards": rng.normal(size=n)}
    agent.reset(TASK, prompt=prompt, num_envs=2)
    before = [agent.context(i) for i in range(2)]
    m = agent.metadata[TASK]
    want_obs = (np.float32(prompt["observations"]) - np.float32(m["obs_mean"])) / (np.float32(m["obs_std"]) + 1e-6)
    np.testing.assert_allclose(before[0]["observations"], want_obs, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(before[1]["rewards"], np.float32(prompt["rewards"]) * agent.reward_scale[1], rtol=1e-6)
    for _ in range(6):
        agent.act(rng.normal(size=(2, 2)).astype(np.float32))
        agent.observe([1.0, 2.0], [False, True])
    for i in range(2):
        for k, v in agent.context(i).items():
            np.testing.assert_array_equal(v, before[i][k])
    # a prompt longer than the context keeps its last context_len transitions
    big = {k: np.concatenate([v] * 5) for k, v in prompt.items()}
    agent.reset(TASK, prompt=big)
    np.testing.assert_allclose(agent.context(0)["rewards"], np.float32(big["rewards"][-32:]) * agent.reward_scale[0], rtol=1e-6)


def test_offline_prompt_from_dataset(ckpt, collected):
    from flowdpt.data.format import read_history
    from flowdpt.data.catalog import scan
    agent = Agent.load(ckpt, device="cpu")
    agent.reset(TASK, prompt=(collected.root, 8))
    ctx = agent.context(0)
    td = [t for t in scan(collected.root) if t.name == TASK][0]
    h = read_history(td.files[0].path)
    assert len(ctx["rewards"]) == 8
    np.testing.assert_allclose(ctx["rewards"], h["reward"][-8:] * agent.reward_scale[0], rtol=1e-6)
    np.testing.assert_allclose(ctx["actions"], h["action"][-8:], rtol=1e-6)


# ------------------------------------------------------------------------------------------------- errors
def test_error_messages(ckpt):
    agent = Agent.load(ckpt, device="cpu")
    with pytest.raises(FlowDPTError, match="before agent.act"):
        agent.act(np.zeros(2))
    with pytest.raises(UnknownTaskError) as e:
        agent.reset("point-goal/angle-004.6")
    msg = str(e.value)
    assert "'point-goal/angle-004.6'" in msg and "not in this checkpoint" in msg and "point-goal/angle-004.5" in msg
    with pytest.raises(UnknownTaskError, match="it knows 5 tasks"):
        agent.reset("zzzz")
    agent.reset(TASK, num_envs=2)
    with pytest.raises(FlowDPTError, match="must follow agent.act"):
        agent.observe([0.0, 0.0])
    with pytest.raises(ValueError, match=r"expects observations of shape \(2, 2\).*got \(2, 3\)"):
        agent.act(np.zeros((2, 3)))
    with pytest.raises(ValueError, match=r"expects observations of shape \(2, 2\).*got \(2,\)"):
        agent.act(np.zeros(2))
    bad = np.zeros((2, 2))
    bad[1, 0] = np.nan
    with pytest.raises(ValueError, match=r"env\(s\) \[1\].*NaN or inf"):
        agent.act(bad)
    bad[1, 0], bad[0, 1] = 0.0, np.inf
    with pytest.raises(ValueError, match=r"env\(s\) \[0\]"):
        agent.act(bad)
    agent.act(np.zeros((2, 2)))
    with pytest.raises(ValueError, match="expected 2 rewards"):
        agent.observe([0.0])
    agent.reset(TASK)
    with pytest.raises(ValueError, match=r"\(1, 2\) or \(2,\)"):
        agent.act(np.zeros(5))
    with pytest.raises(ValueError, match="prompt.*expected observations"):
        agent.reset(TASK, prompt={"observations": np.zeros((4, 3)), "actions": np.zeros((4, 2)),
                                  "rewards": np.zeros(4)})
    with pytest.raises(ValueError, match="prompt.*NaN"):
        agent.reset(TASK, prompt={"observations": np.zeros((4, 2)), "actions": np.full((4, 2), np.nan),
                                  "rewards": np.zeros(4)})
