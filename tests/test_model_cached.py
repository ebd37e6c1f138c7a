"""The cached-context layout (model/cached.py): who attends to whom, cached == recomputed decoding (offline,
online, after FIFO wraps), the training loss at sampled prefixes, and checkpoints."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from flowdpt.data.sampler import GroupBatch
from flowdpt.model import CachedFlowDPT, ModelConfig, build_model

from conftest import TINY_MODEL

GROUPS = {"ga": [3, 2], "gb.v1": [5, 1]}
L = 8


def make(seed: int = 0, **kw) -> CachedFlowDPT:
    torch.manual_seed(seed)
    cfg = ModelConfig(**{**TINY_MODEL, "context_len": L, "layout": "cached", "cached_queries": 5,
                         "groups": {k: list(v) for k, v in GROUPS.items()}, **kw})
    return build_model(cfg).eval()


def batch(group: str, B: int, n: int, seed: int) -> GroupBatch:
    o, a = GROUPS[group]
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=g)  # noqa: E731
    return GroupBatch(group, [f"{group}/t"] * B, r(B, o), r(B, n, o), r(B, n, a), r(B, n), r(B, a))


def test_build_model_picks_the_layout_and_shares_parameter_names():
    from flowdpt.model import FlowDPT
    cached = make()
    assert isinstance(cached, CachedFlowDPT)
    paper = FlowDPT(ModelConfig(**{**TINY_MODEL, "context_len": L, "groups": dict(GROUPS)}))
    assert set(cached.state_dict()) == set(paper.state_dict())
    with pytest.raises(ValueError, match="layout"):
        ModelConfig(layout="bogus")
    with pytest.raises(ValueError, match="cached_queries"):
        ModelConfig(cached_queries=1)


def test_the_context_never_reads_the_query():
    """Keys and values of the context are the same whatever the query: what makes them cacheable."""
    m = make()
    b = batch("ga", 3, L, 1)
    caches = []
    for q in (b.query_observation, b.query_observation + 5.0):
        c = m.new_cache(3, "cpu")
        m.append(c, "ga", torch.arange(3), b.context_observations, b.context_actions, b.context_rewards)
        caches.append(c)
        m.act_cached("ga", c, torch.arange(3), q)
    for k0, k1 in zip(caches[0].keys, caches[1].keys):
        assert torch.equal(k0, k1)


def test_query_copies_do_not_see_each_other():
    """In training, copy j's hidden state is what a lone query with context prefix k_j gets."""
    m = make()
    b = batch("gb.v1", 2, L, 2)
    ks = m.prefixes(L)
    assert ks[0] == 0 and ks[-1] == L and len(ks) == 5
    ctx = m.encoder.context("gb.v1", b.context_observations, b.context_actions, b.context_rewards)
    q = m.encoder.query("gb.v1", b.query_observation).unsqueeze(1)
    slots = torch.arange(1 + L)
    vis = ((slots[None] == 0) | (slots[None] <= ks[:, None]))[None]
    together = m._run(ctx, q.expand(-1, len(ks), -1), vis)
    for j, k in enumerate(ks.tolist()):
        alone = m._run(ctx[:, :k], q, torch.ones(1, 1, 1 + k, dtype=torch.bool))
        torch.testing.assert_close(together[:, j], alone[:, 0], atol=1e-5, rtol=0)


def test_training_loss_at_every_sampled_prefix_and_backward():
    m = make().train()
    out = m([batch("ga", 4, L, 3), batch("gb.v1", 2, L, 4)])
    pp = out["per_position"]
    assert pp.shape == (6, L + 1)
    trained = ~torch.isnan(pp[0])
    assert trained.nonzero().flatten().tolist() == m.prefixes(L).tolist()
    assert torch.isfinite(out["loss"])
    out["loss"].backward()
    assert all(p.grad is not None for p in m.parameters())  # both groups are in the batch


def test_distinct_query_states_per_copy():
    """Each copy's own query state and target reach its loss; one state repeated over the copies is the
    single-query loss, noise for noise; a batch whose copy count is not the model's is refused."""
    m = make().train()
    torch.manual_seed(1)
    b = batch("ga", 3, L, 6)
    n = len(m.prefixes(L))
    qs, ts = torch.randn(3, n, 3), torch.randn(3, n, 2)
    multi = GroupBatch("ga", b.tasks, qs, b.context_observations, b.context_actions, b.context_rewards, ts)
    torch.manual_seed(2)
    got = m([multi])["per_position"][:, m.prefixes(L)]
    rep = GroupBatch("ga", b.tasks, qs[:, :1].expand(-1, n, -1), b.context_observations, b.context_actions,
                     b.context_rewards, ts[:, :1].expand(-1, n, -1))
    single = GroupBatch("ga", b.tasks, qs[:, 0], b.context_observations, b.context_actions, b.context_rewards,
                        ts[:, 0])
    torch.manual_seed(2)
    a = m([rep])["per_position"]
    torch.manual_seed(2)
    torch.testing.assert_close(a, m([single])["per_position"], equal_nan=True)
    assert not torch.allclose(got, a[:, m.prefixes(L)])  # the states differ, so the losses do
    wrong = GroupBatch("ga", b.tasks, qs[:, :2], b.context_observations, b.context_actions, b.context_rewards,
                       ts[:, :2])
    with pytest.raises(ValueError, match="2 query states per sequence, the model 5 copies"):
        m([wrong])


@pytest.mark.parametrize("group", ["ga", "gb.v1"])
def test_cached_decoding_equals_recomputing_offline(group):
    m = make()
    b = batch(group, 3, 6, 5)
    lens = torch.tensor([6, 2, 0])
    c = m.new_cache(3, "cpu")
    for n in (6, 2):  # rows with the same prompt length are appended together, as the Agent does
        rows = torch.nonzero(lens == n).flatten()
        m.append(c, group, rows, b.context_observations[rows, :n], b.context_actions[rows, :n],
                 b.context_rewards[rows, :n])
    noise = torch.randn(3, GROUPS[group][1])
    got = m.act_cached(group, c, torch.arange(3), b.query_observation, noise=noise)
    ref = m.act(group, b.query_observation, b.context_observations, b.context_actions, b.context_rewards,
                ctx_len=lens, noise=noise)
    torch.testing.assert_close(got, ref, atol=1e-5, rtol=0)
    torch.testing.assert_close(m.act_cached(group, c, None, b.query_observation, noise=noise), got)  # all rows


def test_cached_decoding_equals_recomputing_online_after_fifo_wraps():
    """Transitions arrive one at a time (rows at different rates); after 3.5 wraps of the context the cached
    action equals recomputing from the last L transitions, in the Agent's FIFO order."""
    m = make()
    o, a = GROUPS["ga"]
    g = torch.Generator().manual_seed(9)
    B, T = 2, int(3.5 * L)
    c = m.new_cache(B, "cpu")
    hist: list[list[tuple]] = [[] for _ in range(B)]
    for t in range(T):
        rows = torch.tensor([0, 1]) if t % 3 else torch.tensor([0])  # row 1 misses every third step
        q = torch.randn(len(rows), o, generator=g)
        noise = torch.randn(len(rows), a, generator=g)
        got = m.act_cached("ga", c, rows, q, noise=noise)
        ctx = [hist[r][-L:] for r in rows.tolist()]
        n = max(len(x) for x in ctx)
        pad = lambda i, d: torch.stack([torch.stack([s[i] for s in x] + [torch.zeros(d)] * (n - len(x)))  # noqa: E731
                                        if n else torch.zeros(0, d) for x in ctx])
        ref = m.act("ga", q, pad(0, o), pad(1, a), pad(2, 1)[..., 0],
                    ctx_len=torch.tensor([len(x) for x in ctx]), noise=noise)
        torch.testing.assert_close(got, ref, atol=1e-5, rtol=0, msg=f"step {t}")
        r = torch.randn(len(rows), generator=g)
        m.append(c, "ga", rows, q[:, None], got[:, None], r[:, None])
        for k, row in enumerate(rows.tolist()):
            hist[row].append((q[k], got[k], r[k:k + 1]))
    assert c.written.tolist() == [T, T - len(range(0, T, 3))] and c.filled.tolist() == [L, L]


def test_agent_with_the_cached_layout_equals_recomputing(collected, tmp_path):
    """A checkpoint trained with layout cached: the Agent's cached actions equal the model's recomputed
    ones for the Agent's own contexts, online past several FIFO wraps and offline."""
    from flowdpt import Agent
    from flowdpt.training import train
    from conftest import tiny_train_config
    cfg = tiny_train_config(collected.root, tmp_path / "run", model={"layout": "cached", "cached_queries": 6},
                            steps=4)
    agent = Agent.load(train(cfg, progress=False), device="cpu")
    from flowdpt.model.cached import CachedState
    assert agent.model.cfg.layout == "cached"
    task = "linear-lqr/sys-002"
    o = agent.metadata[task]["observation_shape"]["proprio"][0]
    rng = np.random.default_rng(0)
    prompt = {"observations": rng.normal(size=(5, o)), "actions": rng.uniform(-1, 1, (5, 1)),
              "rewards": rng.normal(size=5)}
    for p in (None, prompt):
        agent.reset(task, prompt=p, num_envs=2, seeds=[1, 2])
        assert isinstance(agent.state, CachedState)  # the kept keys and values act, not a recompute
        for step in range(2 * agent.context_len + 16):  # the FIFO wraps twice and a half
            obs = rng.normal(size=(2, o)).astype(np.float32)
            ctx = [agent.context(i) for i in range(2)]
            got = agent.act(obs)
            gen = [torch.Generator().manual_seed(s) for s in (1, 2)]
            for _ in range(step + 1):  # the noise the Agent's generators drew for this step
                noise = torch.stack([torch.randn(1, generator=x) for x in gen])
            n = max(len(c["rewards"]) for c in ctx)
            padded = lambda k, d: torch.tensor(np.stack([np.concatenate([c[k], np.zeros((n - len(c[k]),) + d)])  # noqa: E731
                                                         for c in ctx]), dtype=torch.float32)
            ref = agent.model.act(agent.group, torch.from_numpy(agent._norm(obs)), padded("observations", (o,)),
                                  padded("actions", (1,)), padded("rewards", ()),
                                  ctx_len=torch.tensor([len(c["rewards"]) for c in ctx]), noise=noise)
            np.testing.assert_allclose(got, ref.numpy(), atol=1e-5, rtol=0, err_msg=f"step {step}, prompt {p is not None}")
            agent.observe(rng.normal(size=2))
