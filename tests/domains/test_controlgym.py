"""ControlGym adapter: catalogue, missing-suite error and warning hygiene run everywhere; the Gymnasium wrapper,
the LQR demonstrator and the perturbed variants run only where controlgym is installed."""
from __future__ import annotations

import subprocess
import sys
import warnings

import numpy as np
import pytest

from flowdpt.errors import MissingExtraError
from flowdpt.tasks import get_task, policy_episodes, select_tasks
from flowdpt.tasks.domains import controlgym as cgd


# ------------------------------------------------------------------------------------------ without the suite
def test_catalogue_matches_reference_split():
    tasks = select_tasks("controlgym/*")
    assert len(tasks) == 13 - len(cgd.EXCLUDED)
    for t in tasks:
        assert t.reference is not None and t.split == t.reference["split"], t.name
        assert t.group == f"controlgym-o{t.obs_dim}-a{t.action_dim}"
        assert t.reward_scale == t.reference["reward_scale"]
    assert {t.short_name for t in tasks if t.split == "test"} == {"aircraft_1", "cable_5", "pde_schrodinger"}
    assert get_task("ac1").name == get_task("controlgym/ac1").name == "controlgym/aircraft_1"
    var = select_tasks("controlgym-perturbed/*")
    assert {t.params["base_task"] for t in var} == {n for n in cgd.SYSTEMS if not n.startswith("pde_")}
    # variants of test systems are held out too
    assert all(t.split == "test" for t in var if get_task(t.params["base_task"]).split == "test")
    assert {t.split for t in var} == {"train", "test"}


def test_missing_suite_raises_naming_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "controlgym", None)
    with pytest.raises(MissingExtraError, match="controlgym"):
        get_task("controlgym/cable_1").make_env(0)


def test_importing_flowdpt_leaves_warning_filters_alone():
    # third-party imports (numpy, gymnasium, ...) add their own filters; flowdpt and its registry add none
    code = ("import warnings, numpy, scipy, gymnasium, h5py, torch\n"
            "before = list(warnings.filters)\n"
            "import flowdpt, flowdpt.tasks, flowdpt.collection\n"
            "flowdpt.tasks.all_tasks()\n"
            "assert warnings.filters == before, [f for f in warnings.filters if f not in before]\n")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


# ------------------------------------------------------------------------------------------ with the suite
@pytest.fixture(scope="module")
def cg():
    return pytest.importorskip("controlgym")


def test_controlgym_import_does_not_leak_warning_filters(cg):
    import torch  # noqa: F401  (controlgym imports it; torch's own filters are not ControlGym's doing)
    for m in [m for m in sys.modules if m == "controlgym" or m.startswith("controlgym.")]:
        del sys.modules[m]  # force the import (and h2hinf.py's filterwarnings("error")) to run again
    before = list(warnings.filters)
    cgd.import_controlgym()
    env = get_task("aircraft_1").make_env(0)
    env.reset(seed=0)
    env.step(env.action_space.sample())
    assert "controlgym.controllers.h2hinf" in sys.modules
    assert warnings.filters == before, warnings.filters[:3]
    with pytest.warns(UserWarning):
        warnings.warn("still a warning, not an error", UserWarning)


def test_dims_match_the_catalogue(cg):
    for t in select_tasks("controlgym/*"):
        env = t.make_env(0)
        u = env.unwrapped
        assert (u.n_observation, u.n_action, u.n_state, u.episode_length) == \
            (t.obs_dim, t.action_dim, t.params["n_state"], t.episode_length), t.name


def test_wrapper_is_clean_gymnasium(cg):
    env = get_task("aircraft_1").make_env(0)
    obs, info = env.reset(seed=3, options=None)
    assert obs.dtype == np.float32 and obs.shape == (3,) and info["state"].shape == (5,)
    again, _ = env.reset(seed=3)
    np.testing.assert_array_equal(again, obs)  # seeded reset is reproducible
    x0 = np.zeros(5)
    _, info = env.reset(seed=0, options={"state": x0})
    assert np.linalg.norm(info["state"]) < 2.0
    n, last = 0, None
    while True:
        out = env.step(env.action_space.sample())
        assert len(out) == 5
        obs, r, term, trunc, info = out
        n += 1
        assert obs.dtype == np.float32 and np.all(np.abs(obs) <= 1000) and isinstance(r, float)
        if term or trunc:
            last = (term, trunc)
            break
    assert n == 1000 and last == (False, True)  # the time limit is a truncation


def _mean_return(env, policy, episodes):
    return float(np.mean([e.ret for e in policy_episodes(env, policy, episodes, seed=0)]))


@pytest.mark.parametrize("name", ["aircraft_1", "cable_1", "pde_convection_diffusion_reaction"])
def test_demonstrator_beats_random_by_10x(cg, name):
    task = get_task(name)
    env = task.make_env(0)
    demo = task.make_demonstrator(env)
    env.action_space.seed(0)
    rand = _mean_return(env, lambda o: env.action_space.sample(), 2)
    good = _mean_return(env, demo, 2)
    assert good < 0 and rand < 10 * good, (rand, good)  # costs: -rand >= 10 * -good
    assert demo.radius <= 1.0 + 1e-9


def test_demonstrator_reads_the_true_state(cg):
    env = get_task("cable_1").make_env(0)
    demo = get_task("cable_1").make_demonstrator(env)
    obs, info = env.reset(seed=0)
    np.testing.assert_allclose(demo(obs), np.clip(-demo.K @ info["state"], -10, 10), rtol=1e-5, atol=1e-6)


def test_perturbed_variants_are_seeded_and_solvable(cg):
    a, b = get_task("controlgym-perturbed/aircraft_2-s0001"), get_task("controlgym-perturbed/aircraft_2-s1000")
    e1, e1b, e2 = a.make_env(0), a.make_env(5), b.make_env(0)
    base = get_task("aircraft_2").make_env(0).unwrapped.base
    np.testing.assert_array_equal(e1.unwrapped.base.A, e1b.unwrapped.base.A)  # the variant, not the env seed
    assert not np.allclose(e1.unwrapped.base.A, base.A) and not np.allclose(e1.unwrapped.base.A, e2.unwrapped.base.A)
    demo = a.make_demonstrator(e1)
    e1.action_space.seed(0)
    assert _mean_return(e1, lambda o: e1.action_space.sample(), 1) < 10 * _mean_return(e1, demo, 1)


def test_lqr_falls_back_where_the_riccati_solver_fails():
    # a unitary (rotation) system: scipy's Schur solver may refuse it; value iteration still stabilises it
    th = 0.3
    A = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    B = np.array([[1.0], [0.0]])
    K, _method = cgd.lqr_gain(A, B, np.eye(2), np.eye(1))
    assert cgd.closed_loop_radius(A, B, K) < 1.0
    # singular R + B'PB: the pseudo-inverse gives a finite gain
    K, _ = cgd.lqr_gain(np.eye(2) * 0.5, np.zeros((2, 1)), np.eye(2), np.zeros((1, 1)))
    assert np.all(np.isfinite(K))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        cgd.lqr_gain(A, B, np.eye(2), np.eye(1))
