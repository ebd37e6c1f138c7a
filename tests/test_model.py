"""FlowDPT model: causality, the query-first layout, last-position decoding, once-per-group encoders/heads,
config validation. Tiny sizes (d_model 32, 2 layers) so everything runs in seconds on a CPU."""
from __future__ import annotations

import pytest
import torch

from flowdpt.data.sampler import GroupBatch
from flowdpt.model import PRESETS, FlowDPT, ModelConfig, preset
from flowdpt.model.flowdpt import FlowHead, GaussianHead, Transformer

from conftest import TINY_MODEL

GROUPS = {"ga": [3, 2], "gb.v1": [5, 1]}  # a '.' in a group name must work too (ModuleDict keys)


def tiny(**kw) -> ModelConfig:
    return ModelConfig(**{**TINY_MODEL, "context_len": 16, "groups": {k: list(v) for k, v in GROUPS.items()}, **kw})


def make_model(seed: int = 0, **kw) -> FlowDPT:
    torch.manual_seed(seed)
    return FlowDPT(tiny(**kw)).eval()


def group_batch(group: str, B: int, L: int, seed: int) -> GroupBatch:
    o, a = GROUPS[group]
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=g)  # noqa: E731
    return GroupBatch(group, [f"{group}/task"] * B, r(B, o), r(B, L, o), r(B, L, a), r(B, L), r(B, a))


def clone(gb: GroupBatch) -> GroupBatch:
    return GroupBatch(gb.group, list(gb.tasks), gb.query_observation.clone(), gb.context_observations.clone(),
                      gb.context_actions.clone(), gb.context_rewards.clone(), gb.target_action.clone())


# ---------------------------------------------------------------------------------------------- causality
@pytest.mark.parametrize("qk_norm", [True, False])
def test_transformer_is_causal(qk_norm):
    torch.manual_seed(0)
    tr = Transformer(tiny(qk_norm=qk_norm)).eval()
    T = 10
    x = torch.randn(3, T, 32)
    with torch.no_grad():
        y = tr(x)
        for j in range(T - 1):
            x2 = x.clone()
            x2[:, j + 1:] = torch.randn(3, T - j - 1, 32)
            y2 = tr(x2)
            assert torch.allclose(y2[:, :j + 1], y[:, :j + 1], atol=1e-6, rtol=0), f"position <= {j} changed"
            # not vacuous: the changed positions do change
            assert (y2[:, j + 1:] - y[:, j + 1:]).abs().max() > 1e-3


def test_hidden_is_causal_through_groupbatches():
    """Changing context token j (sequence position j+2) and later never changes hidden states at <= j+1,
    for every modality, through FlowDPT.hidden on a two-group batch."""
    model = make_model()
    L = 6
    batch = [group_batch("ga", 2, L, 1), group_batch("gb.v1", 3, L, 2)]
    with torch.no_grad():
        h = model.hidden(batch)
        assert h.shape == (5, L + 2, 32)
        for j in range(L):
            for field in ("context_observations", "context_actions", "context_rewards"):
                b2 = [clone(g) for g in batch]
                for g in b2:
                    t = getattr(g, field)
                    t[:, j:] = torch.randn_like(t[:, j:]) * 3
                h2 = model.hidden(b2)
                pos = j + 2  # BOS, query, then context tokens
                assert torch.allclose(h2[:, :pos], h[:, :pos], atol=1e-6, rtol=0), (field, j)
                assert (h2[:, pos:] - h[:, pos:]).abs().max() > 1e-4, (field, j)


# ---------------------------------------------------------------------------------------- query-first layout
def test_token_layout_bos_query_context():
    model = make_model()
    enc = model.encoder
    gb = group_batch("ga", 4, 5, 3)
    with torch.no_grad():
        tok = enc("ga", gb.query_observation, gb.context_observations, gb.context_actions, gb.context_rewards)
        assert tok.shape == (4, 2 + 5, 32)
        # position 0: the learned BOS, the same for every row
        assert torch.equal(tok[:, 0], enc.bos.expand(4, -1))
        # position 1: the query = cat(obs_emb(query), zeros)
        assert torch.allclose(tok[:, 1, :15], enc.obs_encoders["ga"](gb.query_observation), atol=1e-6)
        assert torch.equal(tok[:, 1, 15:], torch.zeros(4, 17))
        # positions 2..: cat(obs_emb, act_emb, rew_emb) of each context transition, in order
        want = torch.cat([enc.obs_encoders["ga"](gb.context_observations), enc.acs_encoders["ga"](gb.context_actions),
                          enc.rews_encoders["ga"](gb.context_rewards)], dim=-1)
        assert torch.allclose(tok[:, 2:], want, atol=1e-6)
        # an empty context gives [BOS, query] only
        tok0 = enc("ga", gb.query_observation, gb.context_observations[:, :0], gb.context_actions[:, :0],
                   gb.context_rewards[:, :0])
        assert tok0.shape == (4, 2, 32) and torch.allclose(tok0, tok[:, :2], atol=1e-6)


def test_bos_is_a_learned_parameter():
    model = make_model()
    names = dict(model.named_parameters())
    assert names["encoder.bos"] is model.encoder.bos and model.encoder.bos.requires_grad
    assert model.encoder.bos.shape == (1, 32)
    model.train()
    out = model([group_batch("ga", 2, 4, 4)])
    out["loss"].backward()
    assert model.encoder.bos.grad is not None and model.encoder.bos.grad.abs().sum() > 0


def test_query_position_reads_only_the_query():
    """Hidden state 1 (the query) depends on the query observation, never on the context; BOS on nothing."""
    model = make_model()
    gb = group_batch("gb.v1", 3, 7, 5)
    with torch.no_grad():
        h = model.hidden([gb])
        other = group_batch("gb.v1", 3, 7, 6)
        ctx_changed = clone(other)
        ctx_changed.query_observation = gb.query_observation.clone()
        h2 = model.hidden([ctx_changed])
        assert torch.allclose(h2[:, :2], h[:, :2], atol=1e-6, rtol=0)
        assert (h2[:, 2:] - h[:, 2:]).abs().max() > 1e-3
        q_changed = clone(gb)
        q_changed.query_observation = other.query_observation.clone()
        h3 = model.hidden([q_changed])
        assert torch.allclose(h3[:, 0], h[:, 0], atol=1e-6, rtol=0)  # BOS sees nothing before it
        assert (h3[:, 1] - h[:, 1]).abs().max() > 1e-3
        # the query-only hidden state equals an empty-context run
        empty = clone(gb)
        empty.context_observations = gb.context_observations[:, :0]
        empty.context_actions = gb.context_actions[:, :0]
        empty.context_rewards = gb.context_rewards[:, :0]
        assert torch.allclose(model.hidden([empty])[:, 1], h[:, 1], atol=1e-5)


def test_no_positional_encoding():
    """With one layer, the last position attends to the *set* of tokens before it: permuting them leaves its
    output unchanged, which any positional encoding would break. No position-embedding parameter exists."""
    model = make_model(n_layers=1)
    gb = group_batch("ga", 2, 6, 7)
    perm = torch.tensor([3, 0, 4, 1, 2])  # permute the first 5 context tokens, keep the last in place
    p = clone(gb)
    for f in ("context_observations", "context_actions", "context_rewards"):
        getattr(p, f)[:, :5] = getattr(gb, f)[:, perm]
    with torch.no_grad():
        h, hp = model.hidden([gb]), model.hidden([p])
        assert torch.allclose(hp[:, -1], h[:, -1], atol=1e-5)
        assert (hp[:, 2:7] - h[:, 2:7]).abs().max() > 1e-3  # the permuted positions themselves did change
    assert not [n for n, _ in model.named_parameters() if "pos" in n.lower()]


# ------------------------------------------------------------------------------------ last-position decode
def _full_decode(model, group, q, co, ca, cr, noise, steps):
    tok = model.encoder(group, q, co, ca, cr)
    h = model.transformer(tok)[:, -1]
    return model.head[group].sample(h, steps, noise=noise)


@pytest.mark.parametrize("head", ["flow", "gaussian"])
def test_act_equals_full_decoding_last_row(head):
    model = make_model(head=head)
    gb = group_batch("ga", 4, 9, 8)
    args = (gb.query_observation, gb.context_observations, gb.context_actions, gb.context_rewards)
    noise = torch.randn(4, 2, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        a = model.act("ga", *args, noise=noise, steps=8)
        full = _full_decode(model, "ga", *args, noise, 8)
        assert a.shape == (4, 2)
        assert torch.allclose(a, full, atol=1e-5, rtol=0)
        # the noise matters (the test above is not vacuous)
        b = model.act("ga", *args, noise=noise + 1.0, steps=8)
        assert (b - a).abs().max() > 1e-3


def test_act_all_positions_last_row_matches_act_with_aligned_noise():
    model = make_model()
    B, L, steps = 3, 6, 8
    gb = group_batch("gb.v1", B, L, 9)
    args = (gb.query_observation, gb.context_observations, gb.context_actions, gb.context_rewards)
    with torch.no_grad():
        allpos = model.act_all_positions("gb.v1", *args, steps=steps, generator=torch.Generator().manual_seed(5))
        assert allpos.shape == (B, L + 1, 1)
        # act_all_positions draws (B * (L + 1), a) noise in one go: the last row of each sample is its last
        noise = torch.randn(B * (L + 1), 1, generator=torch.Generator().manual_seed(5)).view(B, L + 1, 1)[:, -1]
        a = model.act("gb.v1", *args, noise=noise, steps=steps)
        assert torch.allclose(a, allpos[:, -1], atol=1e-5, rtol=0)
        # and every earlier row is the decode of that prefix
        k = 2
        noise_k = torch.randn(B * (L + 1), 1, generator=torch.Generator().manual_seed(5)).view(B, L + 1, 1)[:, k]
        ak = model.act("gb.v1", gb.query_observation, gb.context_observations[:, :k], gb.context_actions[:, :k],
                       gb.context_rewards[:, :k], noise=noise_k, steps=steps)
        assert torch.allclose(ak, allpos[:, k], atol=1e-5, rtol=0)


def test_right_padded_contexts_equal_each_row_alone():
    model = make_model()
    lens = [5, 12, 0, 1]
    B, Lmax = len(lens), max(lens)
    gb = group_batch("ga", B, Lmax, 10)  # the pads hold garbage, not zeros: they must be ignored
    noise = torch.randn(B, 2, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        batched = model.act("ga", gb.query_observation, gb.context_observations, gb.context_actions,
                            gb.context_rewards, ctx_len=torch.tensor(lens), noise=noise, steps=8)
        for i, n in enumerate(lens):
            alone = model.act("ga", gb.query_observation[i:i + 1], gb.context_observations[i:i + 1, :n],
                              gb.context_actions[i:i + 1, :n], gb.context_rewards[i:i + 1, :n],
                              noise=noise[i:i + 1], steps=8)
            assert torch.allclose(batched[i], alone[0], atol=1e-5, rtol=0), (i, n)
        # not vacuous: the garbage after row 0's length would change its action if it were read
        full0 = model.act("ga", gb.query_observation[:1], gb.context_observations[:1], gb.context_actions[:1],
                          gb.context_rewards[:1], noise=noise[:1], steps=8)
        assert (full0[0] - batched[0]).abs().max() > 1e-4


def _record_decodes(monkeypatch) -> list[int]:
    """The ``steps`` of every decode, whichever loop runs it (the torch ``heun`` or the CPU kernel)."""
    import flowdpt.model.flowdpt as fm
    from flowdpt.model import cpu_decode
    seen: list[int] = []
    heun_, kernel_ = fm.heun, cpu_decode.heun_flow
    monkeypatch.setattr(fm, "heun", lambda f, x0, steps, **kw: seen.append(steps) or heun_(f, x0, steps, **kw))
    monkeypatch.setattr(cpu_decode, "heun_flow", lambda x0, fixed, w, slope, steps: seen.append(steps)
                        or kernel_(x0, fixed, w, slope, steps))
    return seen


def test_act_uses_flow_steps_from_config_and_steps_override(monkeypatch):
    model = make_model(flow_steps=4)
    gb = group_batch("ga", 2, 3, 11)
    args = (gb.query_observation, gb.context_observations, gb.context_actions, gb.context_rewards)
    seen = _record_decodes(monkeypatch)
    noise = torch.zeros(2, 2)
    with torch.no_grad():
        a4 = model.act("ga", *args, noise=noise)
        a6 = model.act("ga", *args, noise=noise, steps=6)
    assert seen == [4, 6]
    assert not torch.allclose(a4, a6, atol=1e-7)  # the steps reach the solver


# ----------------------------------------------------------------------------- once per group per batch
def _count_calls(model):
    counts, rows, hooks = {}, {}, []
    mods = {}
    for g in GROUPS:
        k = g.replace(".", "_")
        mods[f"obs:{g}"] = model.encoder.obs_encoders[k]
        mods[f"act:{g}"] = model.encoder.acs_encoders[k]
        mods[f"rew:{g}"] = model.encoder.rews_encoders[k]
        head = model.head[g]
        mods[f"head:{g}"] = head.trans_emb if isinstance(head, FlowHead) else head.layers
    for name, m in mods.items():
        def hook(mod, inp, out, name=name):
            counts[name] = counts.get(name, 0) + 1
            rows.setdefault(name, []).append(inp[0].shape[0])
        hooks.append(m.register_forward_hook(hook))
    return counts, rows, hooks


def test_each_groups_encoders_and_head_run_once_per_batch():
    model = make_model().train()
    batch = [group_batch("ga", 3, 5, 12), group_batch("gb.v1", 2, 5, 13)]
    counts, rows, hooks = _count_calls(model)
    out = model(batch)
    for h in hooks:
        h.remove()
    for g, n in (("ga", 3), ("gb.v1", 2)):
        for part in ("obs", "act", "rew", "head"):
            assert counts.get(f"{part}:{g}") == 1, (part, g, counts)
            assert rows[f"{part}:{g}"] == [n], (part, g, rows)  # all of the group's rows at once
    assert out["per_sample"].shape == (5,)
    assert torch.isfinite(out["loss"])


def test_decode_computes_linear_h_once_and_velocity_2m_times(monkeypatch):
    """In the torch loop (GPUs, and CPUs without numba); the CPU kernel is the same loop (test_heads.py)."""
    import flowdpt.model.flowdpt as fm
    from flowdpt.model import cpu_decode
    monkeypatch.setattr(cpu_decode, "kernel", lambda: None)
    evaluations = []
    heun_ = fm.heun
    monkeypatch.setattr(fm, "heun", lambda f, x0, steps, **kw: heun_(
        lambda x, k: evaluations.append(k) or f(x, k), x0, steps, **kw))
    model = make_model(flow_steps=5)
    gb = group_batch("ga", 4, 3, 14)
    counts, rows, hooks = _count_calls(model)
    with torch.no_grad():
        model.act("ga", gb.query_observation, gb.context_observations, gb.context_actions, gb.context_rewards)
    for h in hooks:
        h.remove()
    assert counts["head:ga"] == 1 and rows["head:ga"] == [4]      # trans_emb(h): once per action
    assert len(evaluations) == 2 * 5                               # Heun: 2 evaluations per step
    assert counts["obs:ga"] == counts["act:ga"] == counts["rew:ga"] == 1
    assert "obs:gb.v1" not in counts


def test_forward_loss_covers_every_position_after_bos():
    """loss is the mean of the head's loss at positions 1..L+1 (query and every context prefix); the
    query-only and last-position losses are its first and last columns. Checked by recomputing with the
    same flow noise."""
    model = make_model().train()
    batch = [group_batch("ga", 2, 4, 15), group_batch("gb.v1", 3, 4, 16)]
    torch.manual_seed(123)
    out = model(batch)
    torch.manual_seed(123)
    h = model.hidden(batch)[:, 1:]
    assert h.shape[1] == 5
    per = []
    for g, s in ((batch[0], slice(0, 2)), (batch[1], slice(2, 5))):
        tgt = g.target_action.unsqueeze(1).expand(-1, 5, -1)
        per.append(model.head[g.group].loss(h[s], tgt))
    per = torch.cat(per)
    assert torch.allclose(out["loss"], per.mean(), atol=1e-6)
    assert torch.allclose(out["loss_query_only"], per[:, 0].mean(), atol=1e-6)
    assert torch.allclose(out["loss_last"], per[:, -1].mean(), atol=1e-6)


def test_head_choice_by_config():
    assert isinstance(make_model(head="flow").head["ga"], FlowHead)
    assert isinstance(make_model(head="gaussian").head["gb.v1"], GaussianHead)
    with pytest.raises(ValueError, match="head"):
        tiny(head="diffusion")


# ------------------------------------------------------------------------------------------------ config
def test_model_config_emb_dims_must_sum_to_d_model():
    with pytest.raises(ValueError) as e:
        ModelConfig(d_model=128, obs_emb=63, act_emb=63, rew_emb=3)
    msg = str(e.value)
    assert "d_model" in msg and "63 + 63 + 3 != 128" in msg


def test_model_config_other_checks_and_round_trip():
    with pytest.raises(ValueError, match="n_heads"):
        ModelConfig(**{**TINY_MODEL, "n_heads": 3})
    with pytest.raises(ValueError, match="bogus"):
        ModelConfig.from_dict({**TINY_MODEL, "bogus": 1})
    with pytest.raises(ValueError, match="unknown model preset 'huge'"):
        preset("huge")
    c = tiny()
    assert ModelConfig.from_dict(c.to_dict()) == c


def test_presets():
    p = preset("paper")
    assert (p.n_layers, p.n_heads, p.d_model, p.d_ff, p.context_len) == (16, 24, 1536, 6144, 4096)
    assert (p.obs_emb, p.act_emb, p.rew_emb) == (767, 767, 2)
    assert p.head == "flow" and p.flow_steps == 32 and p.qk_norm and p.bias
    assert p.d_model // p.n_heads == 64
    assert set(PRESETS) >= {"paper", "tiny"}
    t = preset("tiny", context_len=64)
    assert t.context_len == 64
    assert FlowDPT(preset("tiny", groups={"g": [2, 2]})).num_params() < 2_000_000


def test_paper_transformer_parameter_count():
    """The backbone alone, computed in closed form: 16 blocks of (LN, qkv, QK-LN, out, LN, MLP) + final LN."""
    with torch.device("meta"):
        m = FlowDPT(preset("paper"))
    d, f, hd, n = 1536, 6144, 64, 16
    block = 2 * (2 * d) + (3 * d * d + 3 * d) + 2 * (2 * hd) + (d * d + d) + (d * f + f) + (f * d + d)
    assert m.num_params(exclude_groups=True) == n * block + 2 * d + d  # + final LN + BOS
