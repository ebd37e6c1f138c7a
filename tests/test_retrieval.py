"""The retrieval baseline (Retrieve and Play): the nearest context state's action, no model."""
from __future__ import annotations

import numpy as np
import pytest

from flowdpt.errors import FlowDPTError
from flowdpt.evaluation.jobs import EvalJob, load_records, run_jobs
from flowdpt.inference import RetrievalAgent
from flowdpt.inference.agent import trained_nearest
from flowdpt.tasks import get_task

TASK = "point-goal/angle-004.5"   # held out


def test_it_plays_the_nearest_context_action(tiny_run):
    agent = RetrievalAgent.load(tiny_run.ckpt)
    assert agent.context_len == 32 and agent.model is None
    obs = np.array([[0.0, 0.0], [0.8, 0.0], [0.0, 0.8]], np.float32)
    acts = np.array([[0.1, 0.2], [0.3, 0.4], [0.5, 0.6]], np.float32)
    agent.reset(TASK, prompt={"observations": obs, "actions": acts, "rewards": np.zeros(3)}, num_envs=3)
    a = agent.act(np.array([[0.7, 0.1], [0.05, 0.6], [0.1, -0.1]], np.float32), active=np.array([1, 1, 0], bool))
    np.testing.assert_array_equal(a[:2], acts[[1, 2]])
    assert np.isnan(a[2]).all()  # inactive row
    agent.observe(np.zeros(3))
    assert len(agent.context(0)["rewards"]) == 3  # offline: the prompt never changes
    np.testing.assert_array_equal(agent.act(obs)[[0, 1, 2]], acts)  # a prompt state itself: its own action
    agent.reset(TASK)  # online from an empty context: nothing to retrieve
    with pytest.raises(FlowDPTError, match=r"no context.*angle-004\.5.*prompt"):
        agent.act(np.zeros(2, np.float32))


def test_evaluation_with_the_retrieval_policy(tiny_run, tmp_path):
    """``run_jobs(policy="retrieval")`` scores exactly what the retrieval agent does alone with the same prompt,
    own and other prompts alike; jobs it cannot run (an empty context) and unknown policies are errors."""
    from flowdpt.evaluation.prompts import make_prompt
    from flowdpt.evaluation.rollout import run_episodes
    tasks = [get_task(n) for n in ("linear-lqr/sys-000", "linear-lqr/sys-002")]
    jobs = [EvalJob(t.name, "offline", 2, 3, 32, "dataset", label="own") for t in tasks]
    jobs += [EvalJob(t.name, "offline", 2, 3, 32, "dataset", o.name, "other") for t, o in zip(tasks, tasks[::-1])]
    run_jobs(tiny_run.ckpt, jobs, tmp_path, data=tiny_run.data, device="cpu", progress=False, policy="retrieval",
             batch_tasks=1)
    recs = load_records(tmp_path, jobs)
    assert len(recs) == 4 * 2 * 3
    own0 = [r["raw"] for r in recs if r["condition"] == "own" and r["task"] == tasks[0].name]
    alone = run_episodes(RetrievalAgent.load(tiny_run.ckpt), tasks[0], 2, 3,
                         prompt=make_prompt("dataset", tasks[0].name, 32, str(tiny_run.data), 0))
    np.testing.assert_allclose(sorted(own0), sorted(alone.reshape(-1)), rtol=1e-6)
    assert {r["prompt_task"] for r in recs if r["condition"] == "other"} == {t.name for t in tasks}
    with pytest.raises(FlowDPTError, match=r"retrieval policy acts from a prompt: 1 job"):
        run_jobs(tiny_run.ckpt, [EvalJob(TASK, "offline", 1, 1, 0, label="empty")], tmp_path / "e",
                 progress=False, policy="retrieval")
    with pytest.raises(FlowDPTError, match="policy must be one of model, retrieval"):
        run_jobs(tiny_run.ckpt, jobs, tmp_path, progress=False, policy="nearest")


def test_the_model_mixed_with_retrieval(tiny_run):
    """``Agent(retrieval_lambda=lam)``: at a context state itself (d = 0) the action is that state's; elsewhere
    it lies between the model's action and the nearest state's, w = exp(-lam d / d_max); with no context, or
    lam = 0, it is the model's action, draw for draw."""
    from flowdpt import Agent
    obs = np.array([[0.0, 0.0], [0.8, 0.0], [0.0, 0.8]], np.float32)
    acts = np.array([[0.1, 0.2], [0.3, 0.4], [0.5, 0.6]], np.float32)
    prompt = {"observations": obs, "actions": acts, "rewards": np.zeros(3)}
    q = np.array([[0.8, 0.0], [0.5, 0.3]], np.float32)
    agents = {lam: Agent.load(tiny_run.ckpt, device="cpu", retrieval_lambda=lam) for lam in (0.0, 3.0)}
    for ag in agents.values():
        ag.reset(TASK, prompt=prompt, num_envs=2, seeds=[5, 6])
    plain, mixed = agents[0.0].act(q), agents[3.0].act(q)
    np.testing.assert_allclose(mixed[0], acts[1], atol=1e-6)  # on a prompt state: its action
    qn, cn = agents[3.0]._norm(q), agents[3.0].ctx_obs[1, :3]
    d = np.sqrt(((cn - qn[1]) ** 2).sum(1))
    w = np.exp(-3.0 * d.min() / d.max())
    assert 0.05 < w < 0.95, w  # the query sits between the states: a real mix
    np.testing.assert_allclose(mixed[1], w * acts[d.argmin()] + (1 - w) * plain[1], atol=1e-5)
    for ag in agents.values():
        ag.reset(TASK, num_envs=2, seeds=[5, 6])  # online, empty: nothing to retrieve
    np.testing.assert_array_equal(agents[0.0].act(q), agents[3.0].act(q))
    with pytest.raises(ValueError, match="retrieval_lambda must be >= 0.*-1"):
        Agent.load(tiny_run.ckpt, device="cpu", retrieval_lambda=-1)


def _long_prompt(n: int = 80, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {"observations": rng.normal(size=(n, 2)).astype(np.float32),
            "actions": rng.uniform(-1, 1, size=(n, 2)).astype(np.float32),
            "rewards": rng.normal(size=n).astype(np.float32)}


def test_nearest_prompt_selection(tiny_run):
    """``prompt_select="nearest"``: a prompt longer than the context is kept whole, and at every step the model
    sees the ``context_len`` prompt transitions nearest the observation, nearest first: its actions are those
    of an agent given exactly that context as its prompt, draw for draw. A prompt that fits the context, or
    none, acts as with ``last``. Retrieval (alone or mixed) always searches the whole prompt."""
    from flowdpt import Agent
    p, L = _long_prompt(), 32
    q = np.array([[0.3, -0.2], [-1.0, 0.5]], np.float32)
    near = Agent.load(tiny_run.ckpt, device="cpu", prompt_select="nearest")
    near.reset(TASK, prompt=p, num_envs=2, seeds=[1, 2])
    a = near.act(q)
    qn = near._norm(q)
    for i in range(2):
        pn = near._norm(np.repeat(p["observations"][:, None], 2, 1))[:, i]
        order = np.argsort(((pn - qn[i]) ** 2).sum(1), kind="stable")[:L]
        np.testing.assert_allclose(near.context(i)["observations"], pn[order], atol=1e-6)
        np.testing.assert_array_equal(near.context(i)["actions"], p["actions"][order])
        last = Agent.load(tiny_run.ckpt, device="cpu")
        last.reset(TASK, prompt={k: v[order] for k, v in p.items()}, num_envs=2, seeds=[1, 2])
        np.testing.assert_allclose(a[i], last.act(q)[i], atol=1e-4)
    near.observe(np.zeros(2))
    assert len(near.pool_rew[0]) == 80  # offline: the prompt is kept whole and never changes
    short = {k: v[:L] for k, v in p.items()}
    for prompt in (short, None):
        x, y = Agent.load(tiny_run.ckpt, device="cpu"), Agent.load(tiny_run.ckpt, device="cpu", prompt_select="nearest")
        for ag in (x, y):
            ag.reset(TASK, prompt=prompt, num_envs=2, seeds=[3, 4])
        np.testing.assert_array_equal(x.act(q), y.act(q))
    # retrieval searches the whole prompt: a state outside its last L is found, whatever the model sees
    r = RetrievalAgent.load(tiny_run.ckpt)
    r.reset(TASK, prompt=p)
    np.testing.assert_array_equal(r.act(p["observations"][0]), p["actions"][0])
    mixed = Agent.load(tiny_run.ckpt, device="cpu", retrieval_lambda=5.0)
    mixed.reset(TASK, prompt=p, seeds=[0])
    np.testing.assert_allclose(mixed.act(p["observations"][0]), p["actions"][0], atol=1e-6)  # d = 0: w = 1
    assert len(mixed.context()["rewards"]) == L  # the model still sees the prompt's last L
    np.testing.assert_array_equal(mixed.context()["actions"], p["actions"][-L:])
    with pytest.raises(ValueError, match="prompt_select must be one of auto, last, nearest, got 'first'"):
        Agent.load(tiny_run.ckpt, device="cpu", prompt_select="first")


def test_a_jobs_retrieval_lambda_is_the_one_its_batch_acts_with(tiny_run):
    """A job's ``retrieval_lambda`` (a suite's own mix) replaces the agent's for its batch, and the agent's is
    back after it: the records equal those of an agent loaded with that lambda, draw for draw."""
    from dataclasses import replace
    from flowdpt import Agent
    from flowdpt.evaluation.jobs import run_batch_jobs
    job = EvalJob("linear-lqr/sys-000", "offline", 1, 2, 32, "dataset", label="own")
    plain, mixed = (Agent.load(tiny_run.ckpt, device="cpu", retrieval_lambda=lam) for lam in (0.0, 5.0))
    raw = lambda agent, j: [r["raw"] for r in run_batch_jobs(agent, [j], str(tiny_run.data))[0]]  # noqa: E731
    want_mixed, want_plain = raw(mixed, job), raw(plain, job)
    assert want_mixed != want_plain  # the mix changes the episodes, so the next lines can fail
    assert raw(plain, replace(job, retrieval_lambda=5.0)) == want_mixed and plain.retrieval_lambda == 0.0
    assert raw(mixed, replace(job, retrieval_lambda=0.0)) == want_plain and mixed.retrieval_lambda == 5.0


def test_prompt_select_auto(tiny_run):
    """``prompt_select="auto"`` (the default) reads a long prompt as the checkpoint was trained for the task's
    group: the nearest transitions where ``data.nearest_windows`` reached its training tasks (every domain, or
    those of ``data.nearest_domains``), the last ones elsewhere, draw for draw. A held-out task of a domain
    with no training task (Meta-World's ML1 goals) reads as its group's training tasks were trained."""
    from flowdpt import Agent
    base = Agent.load(tiny_run.ckpt, device="cpu")
    domain = base.metadata[TASK]["domain"]
    assert not trained_nearest(base.config, domain)  # the tiny run had no retrieved contexts
    p, q = _long_prompt(), np.array([[0.3, -0.2], [-1.0, 0.5]], np.float32)

    def acts(select, metadata=base.metadata, **data):
        config = {**base.config, "data": {**base.config["data"], **data}}
        ag = Agent(base.model, config, metadata, base.device, prompt_select=select)
        ag.reset(TASK, prompt=p, num_envs=2, seeds=[1, 2])
        return ag.act(q), ag.context(0)["actions"]

    near, last = acts("nearest"), acts("last")
    assert not np.array_equal(near[1], last[1])
    for data, want in (({}, last), ({"nearest_windows": 0.3}, near),
                       ({"nearest_windows": 0.3, "nearest_domains": [domain]}, near),
                       ({"nearest_windows": 0.3, "nearest_domains": ["another-domain"]}, last),
                       ({"nearest_windows": 0.0, "nearest_domains": [domain]}, last)):
        got = acts("auto", **data)
        np.testing.assert_array_equal(got[1], want[1])
        np.testing.assert_array_equal(got[0], want[0])
    assert acts("last", nearest_windows=0.3)[1].tolist() == last[1].tolist()  # an explicit choice wins
    held_out = {**base.metadata, TASK: {**base.metadata[TASK], "domain": "held-out-goals"}}
    got = acts("auto", held_out, nearest_windows=0.3, nearest_domains=[domain])
    np.testing.assert_array_equal(got[1], near[1])


def test_retrieval_option_errors(tiny_run, tmp_path):
    jobs = [EvalJob("linear-lqr/sys-000", "offline", 1, 1, 32, "dataset", label="own")]
    with pytest.raises(FlowDPTError, match=r"retrieval policy plays the nearest.*retrieval_lambda=3.*policy 'model'"):
        run_jobs(tiny_run.ckpt, jobs, tmp_path, progress=False, policy="retrieval", retrieval_lambda=3)
    with pytest.raises(FlowDPTError, match="prompt_select must be one of auto, last, nearest, got 'all'"):
        run_jobs(tiny_run.ckpt, jobs, tmp_path, progress=False, prompt_select="all")
    with pytest.raises(FlowDPTError, match="retrieval_lambda=2 mixes"):
        RetrievalAgent.load(tiny_run.ckpt, retrieval_lambda=2)
    from dataclasses import replace
    with pytest.raises(FlowDPTError, match=r"retrieval policy plays the nearest.*retrieval_lambda=0\.5"):
        run_jobs(tiny_run.ckpt, [replace(jobs[0], retrieval_lambda=0.5)], tmp_path, progress=False,
                 policy="retrieval")
