"""The action heads: Heun's method on known fields, the Fourier time embedding, the Gaussian NLL, and the
point of the flow head: it reproduces a bimodal target a Gaussian head cannot."""
from __future__ import annotations

import math

import pytest
import torch
from scipy.linalg import expm

from flowdpt.model import ModelConfig, heun
from flowdpt.model.flowdpt import FlowHead, GaussianHead, TimeFourier

from conftest import TINY_MODEL

CFG = ModelConfig(**TINY_MODEL)  # d_model 32


# --------------------------------------------------------------------------------------------------- Heun
A = torch.tensor([[-0.5, 0.5], [-0.5, -0.5]], dtype=torch.float64)  # a damped rotation


def _linear_error(steps: int) -> float:
    x0 = torch.tensor([[1.0, 0.0], [0.0, 1.0], [0.6, -0.8]], dtype=torch.float64)  # unit-size states
    x1 = heun(lambda x, t: x @ A.T, x0, steps)
    exact = x0 @ torch.from_numpy(expm(A.numpy())).T
    return float((x1 - exact).abs().max())


def _relax_error(steps: int) -> float:
    """dx/dt = a - x (time-independent, affine): x(1) = a + (x0 - a) e^-1."""
    a = torch.tensor([[0.5, -0.5, 1.0]], dtype=torch.float64)
    x0 = torch.zeros(1, 3, dtype=torch.float64)
    x1 = heun(lambda x, t: a - x, x0, steps)
    return float((x1 - (a + (x0 - a) * math.exp(-1.0))).abs().max())


def _time_error(steps: int) -> float:
    """dx/dt = -t x (the field depends on t): x(1) = x0 e^-1/2. Pins the time grid Heun feeds the field."""
    x0 = torch.tensor([[1.0], [-1.0]], dtype=torch.float64)
    x1 = heun(lambda x, t: -t * x, x0, steps)
    return float((x1 - x0 * math.exp(-0.5)).abs().max())


@pytest.mark.parametrize("err", [_linear_error, _relax_error, _time_error])
def test_heun_integrates_known_fields_to_1e_4_with_32_steps(err):
    assert err(32) < 1e-4


@pytest.mark.parametrize("err", [_linear_error, _relax_error, _time_error])
def test_heun_is_second_order(err):
    """Doubling the steps divides the error by ~4 (Euler would give 2, RK4 16)."""
    e16, e32, e64 = err(16), err(32), err(64)
    for r in (e16 / e32, e32 / e64):
        assert 3.5 < r < 4.5, (e16, e32, e64)


def test_heun_details():
    # exact for a field linear in t (the trapezoid rule integrates it exactly), and over [t0, t1]
    x0 = torch.zeros(2, 1, dtype=torch.float64)
    assert torch.allclose(heun(lambda x, t: t, x0, 3), torch.full((2, 1), 0.5, dtype=torch.float64), atol=1e-12)
    assert torch.allclose(heun(lambda x, t: t, x0, 1, t0=1.0, t1=3.0), torch.full((2, 1), 4.0, dtype=torch.float64))
    # the time handed to the field is (N, 1) in the state's dtype; 2 evaluations per step
    seen = []

    def field(x, t):
        seen.append((tuple(t.shape), t.dtype, float(t[0, 0])))
        return torch.zeros_like(x)
    heun(field, torch.zeros(5, 3, dtype=torch.float64), 4)
    assert len(seen) == 8 and all(s[:2] == ((5, 1), torch.float64) for s in seen)
    assert [s[2] for s in seen] == [0.0, 0.25, 0.25, 0.5, 0.5, 0.75, 0.75, 1.0]
    with pytest.raises(ValueError, match="steps"):
        heun(field, torch.zeros(1, 1), 0)


# ---------------------------------------------------------------------------------------- Fourier and heads
def test_time_fourier_learnable_log_spaced_frequencies():
    tf = TimeFourier(32, 1.0, 1000.0)
    f = tf.freqs.detach().double()
    assert isinstance(tf.freqs, torch.nn.Parameter) and tf.freqs.requires_grad and f.shape == (16,)
    assert abs(f[0] - 1.0) < 1e-6 and abs(f[-1] - 1000.0) < 1e-3
    ratios = f[1:] / f[:-1]
    assert torch.allclose(ratios, ratios[0].expand_as(ratios), rtol=1e-5)  # log-spaced
    t = torch.tensor([[0.0], [0.5]])
    e = tf(t)
    assert e.shape == (2, 32)
    assert torch.allclose(e[0], torch.cat([torch.zeros(16), torch.ones(16)]))
    assert torch.allclose(e[1, :16], torch.sin(0.5 * tf.freqs), atol=1e-6)


def test_flow_head_sample_is_deterministic_given_noise():
    torch.manual_seed(0)
    head = FlowHead(CFG, 3)
    h = torch.randn(4, 32)
    noise = torch.randn(4, 3)
    with torch.no_grad():
        a, b = head.sample(h, 8, noise=noise), head.sample(h, 8, noise=noise)
        assert torch.equal(a, b) and a.shape == (4, 3)
        g1, g2 = torch.Generator().manual_seed(7), torch.Generator().manual_seed(7)
        assert torch.equal(head.sample(h, 8, generator=g1), head.sample(h, 8, generator=g2))
        # sample = Heun on the velocity field from the noise
        hc = head.trans_emb(h)
        assert torch.allclose(a, heun(lambda x, t: head.velocity(hc, x, t), noise, 8), atol=1e-6)


@pytest.mark.parametrize("rows,steps", [(1, 32), (7, 8)])
def test_cpu_decode_kernel_equals_the_torch_loop(monkeypatch, rows, steps):
    """The compiled CPU decode (model/cpu_decode.py) and the torch loop give the same actions."""
    from flowdpt.model import cpu_decode
    assert cpu_decode.kernel() is not None  # numba is a dependency: the fast path is what runs here
    torch.manual_seed(1)
    head = FlowHead(CFG, 3)
    h, noise = torch.randn(rows, 32), torch.randn(rows, 3)
    with torch.no_grad():
        fast = head.sample(h, steps, noise=noise)
        monkeypatch.setattr(cpu_decode, "kernel", lambda: None)
        slow = head.sample(h, steps, noise=noise)
    assert fast.dtype == slow.dtype == torch.float32 and fast.shape == (rows, 3)
    torch.testing.assert_close(fast, slow, atol=1e-5, rtol=0)
    assert not torch.allclose(fast, noise, atol=1e-3)  # the flow moved the noise


def test_flow_loss_is_rectified_flow_and_zero_for_the_true_field():
    """With a velocity field that is exactly a* - x0 along the straight path, the loss vanishes; the loss
    is per row (averaged over action dims only)."""
    torch.manual_seed(0)
    head = FlowHead(CFG, 2)
    h = torch.randn(6, 5, 32)
    target = torch.randn(6, 5, 2)
    loss = head.loss(h, target)
    assert loss.shape == (6, 5) and (loss > 0).all()

    # A constant target c: the exact velocity of the straight path x_t = (1-t) x0 + t c is (c - x_t)/(1 - t).
    class Exact(FlowHead):
        def velocity(self, hc, x, t):
            return (c - x) / (1 - t)
    c = torch.tensor([0.7, -0.2])
    ex = Exact(CFG, 2)
    assert ex.loss(h, c.expand(6, 5, 2)).max() < 1e-6


def test_gaussian_head_nll_matches_torch_normal():
    torch.manual_seed(0)
    head = GaussianHead(CFG, 3)
    h = torch.randn(5, 32)
    target = torch.randn(5, 3)
    mean, log_std = head.dist(h)
    want = -torch.distributions.Normal(mean, log_std.exp()).log_prob(target).mean(-1)
    assert torch.allclose(head.loss(h, target), want, atol=1e-5)
    eps = torch.randn(5, 3)
    assert torch.allclose(head.sample(h, noise=eps), mean + log_std.exp() * eps, atol=1e-6)


# ------------------------------------------------------------------------------------------------ bimodal
def _train(head, h, steps=400, batch=256, lr=3e-3, seed=1):
    opt = torch.optim.Adam(head.parameters(), lr=lr)
    g = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        target = (torch.randint(0, 2, (batch, 1), generator=g) * 2 - 1).float()  # +-1, 50/50
        loss = head.loss(h.expand(batch, -1), target).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()


def _fractions(x: torch.Tensor) -> dict[str, float]:
    x = x.double()
    return {"plus": float(((x - 1).abs() < 0.3).double().mean()), "minus": float(((x + 1).abs() < 0.3).double().mean()),
            "zero": float((x.abs() < 0.3).double().mean()), "mean": float(x.mean()), "std": float(x.std())}


def test_flow_head_reproduces_both_modes_gaussian_head_cannot():
    torch.manual_seed(0)
    h = torch.randn(1, 32)  # one fixed conditioning vector
    flow, gauss = FlowHead(CFG, 1), GaussianHead(CFG, 1)
    _train(flow, h)
    _train(gauss, h)
    with torch.no_grad():
        fs = flow.sample(h.expand(2000, -1), 32, generator=torch.Generator().manual_seed(2)).squeeze(-1)
        gs = gauss.sample(h.expand(2000, -1), generator=torch.Generator().manual_seed(2)).squeeze(-1)
    f, g = _fractions(fs), _fractions(gs)
    # flow: both modes, about half each, almost nothing in between
    assert f["plus"] > 0.3 and f["minus"] > 0.3, f
    assert f["plus"] + f["minus"] > 0.85, f
    assert f["zero"] < 0.05, f
    # Gaussian: the best unimodal fit to +-1 is N(0, 1): centred at 0, wide, not concentrated at the modes
    assert abs(g["mean"]) < 0.15 and 0.8 < g["std"] < 1.2, g
    assert g["plus"] + g["minus"] < 0.45, g   # N(0,1) puts ~0.29 there
    assert g["zero"] > 0.15, g                # and ~0.24 near 0
    assert f["plus"] + f["minus"] > g["plus"] + g["minus"] + 0.4
