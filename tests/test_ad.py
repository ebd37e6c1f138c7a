"""The AD baseline (model/ad.py, data/windows.py, the agent's ADState): ALiBi, causal masking, episode-start
padding, cached == recomputed actions (online, after the window slides, after a prompt), the sampler's
chronological windows of behaviour actions, training through the Trainer and acting through the Agent."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from flowdpt.data.windows import ADDataset, WindowBatch, collate_windows
from flowdpt.model import ADModel, FlowDPT, ModelConfig, build_model
from flowdpt.model.ad import alibi_bias, alibi_slopes, block_step

from conftest import TINY_MODEL, decode, tiny_train_config

GROUPS = {"ga": [3, 2], "gb.v1": [5, 1]}
L = 6


def make(seed: int = 0, **kw) -> ADModel:
    torch.manual_seed(seed)
    cfg = ModelConfig(**{**TINY_MODEL, "context_len": L, "layout": "ad", "flow_steps": 6,
                         "groups": {k: list(v) for k, v in GROUPS.items()}, **kw})
    return build_model(cfg).eval()


def stream(group: str, B: int, T: int, seed: int, every: int = 5) -> dict[str, torch.Tensor]:
    """Random token inputs (B, T, ...) with an episode start every ``every`` steps (and at step 0)."""
    o, a = GROUPS[group]
    g = torch.Generator().manual_seed(seed)
    start = (torch.arange(T) % every == 0)[None].expand(B, T).clone()
    return {"obs": torch.randn(B, T, o, generator=g), "prev_act": torch.randn(B, T, a, generator=g),
            "prev_rew": torch.randn(B, T, generator=g), "start": start}


def window_batch(group: str, s: dict[str, torch.Tensor], target: torch.Tensor | None = None) -> WindowBatch:
    B = s["obs"].shape[0]
    tgt = target if target is not None else torch.zeros(*s["prev_act"].shape)
    return WindowBatch(group, [f"{group}/t"] * B, s["obs"], s["prev_act"], s["prev_rew"], s["start"], tgt)


# ------------------------------------------------------------------------------------------------ ALiBi
def test_alibi_slopes_follow_the_reference_rule():
    assert torch.allclose(alibi_slopes(4), torch.tensor([2.0 ** -2, 2.0 ** -4, 2.0 ** -6, 2.0 ** -8]))
    # 6 heads: the 4-head slopes, then every other one of the 8-head slopes (2^-1, 2^-3)
    assert torch.allclose(alibi_slopes(6), torch.tensor([2.0 ** -2, 2.0 ** -4, 2.0 ** -6, 2.0 ** -8,
                                                         2.0 ** -1, 2.0 ** -3]))
    with pytest.raises(ValueError, match="n_heads"):
        alibi_slopes(0)


def test_alibi_bias_is_minus_slope_times_distance_inside_the_window():
    slopes = torch.tensor([0.5, 0.25])
    pos = torch.arange(5)[None]
    bias = alibi_bias(slopes, pos, pos, window=3)  # (1, H, 5, 5)
    for h, s in enumerate(slopes.tolist()):
        for i in range(5):
            for j in range(5):
                want = -s * (i - j) if 0 <= i - j < 3 else -math.inf
                assert bias[0, h, i, j].item() == want, (h, i, j)
    # a key slot marked invalid is masked whatever its distance
    valid = torch.tensor([[True, False, True, True, True]])
    assert bias[0, 0, 1, 1] == 0 and alibi_bias(slopes, pos, pos, 3, valid)[0, 0, 1, 1] == -math.inf


def test_block_attention_adds_the_bias_to_the_logits():
    """What block_step computes equals softmax(q k^T / sqrt(hd) + bias) v written out by hand."""
    m = make()
    b = m.transformer.blocks[0]
    x = torch.randn(2, 5, m.cfg.d_model)
    pos = torch.arange(5)[None]
    bias = alibi_bias(m.slopes(x.device), pos, pos, L)
    att = b.attention
    q, k, v = att.in_proj(b.norm1(x)).view(2, 5, 3, att.n_heads, att.head_dim).unbind(2)
    q, k, v = att.q_norm(q).transpose(1, 2), att.k_norm(k).transpose(1, 2), v.transpose(1, 2)
    w = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(att.head_dim) + bias, dim=-1)
    y = att.out_proj((w @ v).transpose(1, 2).reshape(2, 5, -1))
    h = x + y
    want = h + b.mlp(b.norm2(h))
    got, kk, vv = block_step(b, x, bias)
    assert torch.allclose(got, want, atol=1e-5) and torch.equal(kk, k) and torch.equal(vv, v)
    assert not torch.allclose(block_step(b, x, torch.zeros_like(bias))[0], want, atol=1e-3)  # the bias matters


# ------------------------------------------------------------------------------------- model and loss
def test_build_model_shares_the_dpt_modules():
    ad = make()
    assert isinstance(ad, ADModel)
    paper = FlowDPT(ModelConfig(**{**TINY_MODEL, "context_len": L, "groups": dict(GROUPS)}))
    assert set(ad.state_dict()) - {"encoder.act_pad", "encoder.rew_pad"} == set(paper.state_dict()) - {"encoder.bos"}
    with pytest.raises(ValueError, match="'ad'"):
        ModelConfig(layout="bogus")


@pytest.mark.parametrize("head", ["flow", "gaussian"])
def test_loss_at_every_position_and_its_shapes(head):
    m = make(head=head).train()
    sa, sb = stream("ga", 3, L, 1), stream("gb.v1", 2, L, 2)
    batch = [window_batch("ga", sa, torch.randn(3, L, 2)), window_batch("gb.v1", sb, torch.randn(2, L, 1))]
    out = m(batch)
    assert out["per_position"].shape == (5, L) and out["per_sample"].shape == (5,)
    assert torch.allclose(out["loss"], out["per_position"].mean())
    out["loss"].backward()
    assert m.encoder.act_pad.grad is not None and m.encoder.obs_encoders["gb_v1"].layers[0].weight.grad is not None


def test_a_future_token_never_changes_an_earlier_output():
    m = make()
    s = stream("ga", 2, L, 3)
    h0 = m.hidden([window_batch("ga", s)])
    for t in (0, 2, L - 1):
        s2 = {k: v.clone() for k, v in s.items()}
        s2["obs"][:, t] += 3.0
        s2["prev_act"][:, t] -= 2.0
        s2["start"][:, t] = ~s2["start"][:, t]
        h1 = m.hidden([window_batch("ga", s2)])
        assert torch.equal(h1[:, :t], h0[:, :t]), t
        assert not torch.allclose(h1[:, t], h0[:, t]), t


def test_episode_starts_take_the_padding_for_the_previous_action_and_reward():
    m = make()
    s = stream("ga", 1, L, 4, every=3)  # starts at steps 0 and 3
    tok = m.encoder.tokens("ga", s["obs"], s["prev_act"], s["prev_rew"], s["start"])
    moved = m.encoder.tokens("ga", s["obs"], s["prev_act"] + 5.0, s["prev_rew"] - 5.0, s["start"])
    o, a = m.cfg.obs_emb, m.cfg.act_emb
    for t in (0, 3):  # episode starts: the previous step does not enter, the pads stand in
        assert torch.equal(tok[0, t], moved[0, t])
        assert torch.equal(tok[0, t, o:o + a], m.encoder.act_pad) and torch.equal(tok[0, t, o + a:], m.encoder.rew_pad)
    for t in (1, 2, 4, 5):  # elsewhere it does
        assert not torch.allclose(tok[0, t, o:], moved[0, t, o:])
        assert torch.equal(tok[0, t, :o], moved[0, t, :o])


# ------------------------------------------------------------------------------------------------ cache
@pytest.mark.parametrize("head", ["flow", "gaussian"])
def test_cached_actions_equal_recomputed_ones_as_the_window_slides(head):
    """Step by step through a stream 4 windows long, with one row idle on some steps: every cached action is
    the uncached model's action over the row's whole stream (banded mask), same noise."""
    m = make(head=head)
    T, B = 4 * L + 3, 2
    s = stream("ga", B, T, 5)
    noise = torch.randn(T, B, 2, generator=torch.Generator().manual_seed(9))
    cache = m.new_cache(B, "cpu")
    seen = [[], []]  # the steps each row has taken
    worst = 0.0
    for t in range(T):
        rows = torch.tensor([0]) if t % 4 == 1 else torch.arange(B)  # row 1 idles every 4th step
        for r in rows.tolist():
            seen[r].append(t)
        every = len(rows) == B
        a, pending = m.act_cached("ga", cache, None if every else rows, s["obs"][rows, t], s["prev_act"][rows, t],
                                  s["prev_rew"][rows, t], s["start"][rows, t], noise=noise[t, rows])
        again, _ = m.act_cached("ga", cache, None if every else rows, s["obs"][rows, t], s["prev_act"][rows, t],
                                s["prev_rew"][rows, t], s["start"][rows, t], noise=noise[t, rows])
        assert torch.equal(a, again)  # acting without commit leaves the cache as it was
        m.commit(cache, pending)
        for i, r in enumerate(rows.tolist()):
            idx = torch.tensor(seen[r])
            ref = m.act("ga", s["obs"][r:r + 1, idx], s["prev_act"][r:r + 1, idx], s["prev_rew"][r:r + 1, idx],
                        s["start"][r:r + 1, idx], noise=noise[t, r:r + 1])
            worst = max(worst, (a[i] - ref[0]).abs().max().item())
    assert len(seen[0]) > 3 * L and cache.written.tolist() == [len(seen[0]), len(seen[1])]
    assert worst <= 1e-5, worst


def test_a_prompt_encoded_once_then_own_steps_equal_the_whole_stream():
    """Offline: a prompt longer than two windows goes in as one prefix (chunked), the agent's steps after it."""
    m = make()
    P, n = 2 * L + 3, L + 2
    s = stream("gb.v1", 3, P + n, 6, every=4)
    noise = torch.randn(n, 3, 1, generator=torch.Generator().manual_seed(2))
    cache = m.new_cache(3, "cpu")
    m.append(cache, "gb.v1", torch.arange(3), s["obs"][:, :P], s["prev_act"][:, :P], s["prev_rew"][:, :P],
             s["start"][:, :P])
    for j in range(n):
        t = P + j
        a, pending = m.act_cached("gb.v1", cache, None, s["obs"][:, t], s["prev_act"][:, t], s["prev_rew"][:, t],
                                  s["start"][:, t], noise=noise[j])
        m.commit(cache, pending)
        ref = m.act("gb.v1", s["obs"][:, :t + 1], s["prev_act"][:, :t + 1], s["prev_rew"][:, :t + 1],
                    s["start"][:, :t + 1], noise=noise[j])
        assert (a - ref).abs().max().item() <= 1e-5, j
    with pytest.raises(ValueError, match="at most context_len"):
        m.commit(cache, (None, [torch.zeros(3, 2, L + 1, 16)], [torch.zeros(3, 2, L + 1, 16)]))


# ---------------------------------------------------------------------------------------------- sampler
def test_windows_are_chronological_and_target_the_behaviour_actions(handmade):
    ds = ADDataset(handmade.root, context_len=32, tasks="handmade/*", obs_norm="none", seed=4, samples_per_epoch=40)
    files = {(t.tid, i): f for t in handmade.tasks.values() for i, f in enumerate(t.files)}
    contiguous = 0
    for i in range(len(ds)):
        it = ds[i]
        tid, fid, g = decode(it["observations"])
        assert len(set(tid)) == 1 and len(set(fid)) == 1 and np.all(g == it["steps"])
        assert np.all(np.diff(g) > 0)  # chronological, never permuted
        f = files[(tid[0], fid[0])]
        assert np.allclose(it["target_actions"], f["action"][g])  # the actions taken, not the demonstrator's
        assert not np.allclose(it["target_actions"][:, 0], f["demonstrator_action"][g, 0])
        prev = np.concatenate([[it["steps"][0] - 1], g[:-1]]) if np.all(np.diff(g) == 1) else None
        if prev is not None:  # a contiguous window: each token carries the step before it
            contiguous += 1
            assert np.allclose(it["prev_actions"], f["action"][prev])
            scale = handmade.tasks[next(n for n, t in handmade.tasks.items() if t.tid == tid[0])].meta.get(
                "reward_scale", 1.0)
            assert np.allclose(it["prev_rewards"], f["reward"][prev] * scale, rtol=1e-5)
        assert np.array_equal(it["episode_start"], f["step_num"][g] == 0)
    assert contiguous > len(ds) // 2 and any(ds[i]["episode_start"].any() for i in range(len(ds)))
    batch = collate_windows([ds[i] for i in range(6)])
    assert sum(len(b) for b in batch) == 6 and batch[0].observations.shape[1:] == (32, 4)
    with pytest.raises(ValueError, match="no 'independent_query'"):
        ADDataset(handmade.root, context_len=32, independent_query=0.5)


# ------------------------------------------------------------------------------- trainer and Agent
@pytest.fixture(scope="module")
def ad_ckpt(collected, tmp_path_factory):
    from flowdpt.training import train
    out = tmp_path_factory.mktemp("ad-run") / "run"
    cfg = tiny_train_config(collected.root, out, steps=6, save_every=0, model={"layout": "ad", "context_len": 8})
    return train(cfg, progress=False)


def test_ad_trains_through_the_trainer(ad_ckpt):
    import json
    rows = [json.loads(x) for x in (ad_ckpt.parent.parent / "metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["step"] == 6 and all(math.isfinite(r["loss"]) for r in rows)
    assert set(rows[-1]["context_curve"]) == {"point-goal", "linear-lqr"}


def test_the_agent_acts_from_its_stream_as_the_model_would_from_scratch(ad_ckpt):
    """An online AD agent over 3 windows with episode ends: each action is the uncached model's over the
    stream of (normalised obs, previous action, scaled previous reward, padding after an episode end)."""
    from flowdpt.inference import Agent
    agent = Agent.load(ad_ckpt, device="cpu")
    task = "point-goal/angle-000.0"
    m, meta = agent.model, agent.metadata[task]
    mean, std = np.asarray(meta["obs_mean"], np.float32), np.asarray(meta["obs_std"], np.float32) + np.float32(1e-6)
    agent.reset(task, num_envs=2, seeds=[1, 2])
    rng = np.random.default_rng(0)
    obs_l, act_l, rew_l, start_l = [], [], [], []
    start = np.ones(2, bool)
    for t in range(3 * m.cfg.context_len):
        obs = rng.uniform(-1, 1, (2, 2)).astype(np.float32)
        noise = rng.normal(size=(2, 2)).astype(np.float32)
        a = agent.act(obs, noise=noise)
        obs_l.append((obs - mean) / std)
        start_l.append(start.copy())
        ref = m.act("point-goal", torch.tensor(np.stack(obs_l, 1)),
                    torch.tensor(np.stack([np.zeros((2, 2), np.float32)] + act_l, 1)),
                    torch.tensor(np.stack([np.zeros(2, np.float32)] + rew_l, 1)), torch.tensor(np.stack(start_l, 1)),
                    noise=torch.tensor(noise))
        assert np.abs(a - ref.numpy()).max() <= 1e-5, t
        r = rng.normal(size=2).astype(np.float32)
        start = np.array([t % 5 == 4, t % 7 == 6])
        agent.observe(r, start)
        act_l.append(a)
        rew_l.append(r * np.float32(meta["reward_scale"]))


def test_the_harness_evaluates_an_ad_checkpoint_online_and_offline(ad_ckpt, collected, tmp_path):
    from flowdpt.evaluation.jobs import EvalJob, load_records, run_jobs
    task = "point-goal/angle-004.5"
    jobs = [EvalJob(task, "online", 3, 2), EvalJob(task, "offline", 1, 2, 8, "demonstrator"),
            EvalJob(task, "offline", 1, 2, 8, "dataset")]
    run_jobs(ad_ckpt, jobs, tmp_path / "eval", data=collected.root, device="cpu", progress=False, steps=4)
    recs = load_records(tmp_path / "eval", jobs)
    assert len(recs) == 2 * 3 + 2 + 2 and all(math.isfinite(r["normalized"]) for r in recs)
