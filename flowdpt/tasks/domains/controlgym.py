"""``controlgym``: the reference's 13 ControlGym tasks (controlgym 1.0.0), plus seeded perturbed variants.

``controlgym/<name>`` are the reference's tasks under its names (``aircraft_k`` is controlgym's ``ack``,
``cable_k`` ``cmk``, ``pde_X`` ``X``) and train/test types, built as it builds them: ``action_limit=10``, observations
clipped to +-1000, PDEs with controlgym's default 10 sensors and 8 actuators (the layout its group ``pde-8-10`` and
expert scores match). The action is the control only (the reference appended the disturbance to it, letting the
agent set the process noise). controlgym's timing is kept: ``step``'s observation is measured at the state *before*
the step (``y_t = C x_t + noise``) while ``info["state"]`` is ``x_{t+1}``. The demonstrator is infinite-horizon
discrete LQR on the true state (:func:`lqr_gain`). ``controlgym-perturbed/<name>-s<seed>`` perturb ``A`` and ``B``
(:func:`perturbed_system`): seeds 0-15 of train tasks train; seeds 1000-1003, and every variant of a test task, are
held-out systems for in-context identification.

ControlGym's own import turns every warning into an error process-wide (``controllers/h2hinf.py``);
:func:`import_controlgym` undoes that."""
from __future__ import annotations

import warnings
from typing import Any

import gymnasium as gym
import numpy as np

from ...errors import FlowDPTError, MissingExtraError
from . import INSTALL_ALL, package_json
from ..base import Demonstrator, Task
from .. import registry

DOMAIN = "controlgym"
PERTURBED_DOMAIN = "controlgym-perturbed"
EXTRA = "controlgym"
SUITE_VERSION = "1.0.0"
INSTALL_HINT = f"`{INSTALL_ALL}` (ControlGym alone: `pip install --no-deps controlgym==1.0.0` into a gymnasium 1.x env)"
ACTION_LIMIT = 10.0
OBSERVATION_LIMIT = 1000.0
PDE_KWARGS = {"n_observation": 10, "n_action": 8}
SCORES_FILE = "controlgym_scores.json"

# reference name -> (controlgym id, split, obs_dim, action_dim, n_state, episode_length); dims verified by tests
SYSTEMS: dict[str, tuple[str, str, int, int, int, int]] = {
    "aircraft_1": ("ac1", "test", 3, 3, 5, 1000),
    "aircraft_2": ("ac2", "train", 3, 3, 5, 1000),
    "aircraft_4": ("ac4", "train", 2, 1, 9, 1000),
    "aircraft_5": ("ac5", "train", 5, 1, 9, 1000),
    "aircraft_6": ("ac6", "train", 5, 4, 10, 1000),
    "cable_1": ("cm1", "train", 2, 1, 20, 1000),
    "cable_2": ("cm2", "train", 2, 1, 60, 1000),
    "cable_3": ("cm3", "train", 2, 1, 120, 1000),
    "cable_4": ("cm4", "train", 2, 1, 240, 1000),
    "cable_5": ("cm5", "test", 2, 1, 480, 1000),
    "pde_convection_diffusion_reaction": ("convection_diffusion_reaction", "train", 10, 8, 200, 100),
    "pde_wave": ("wave", "train", 10, 8, 200, 200),
    "pde_schrodinger": ("schrodinger", "test", 10, 8, 256, 500),
}
# Tasks of the reference left out, with the reason (none at present: every one has a stable LQR).
EXCLUDED: dict[str, str] = {}
PERTURB_SCALE = 0.25
PERTURB_TRAIN_SEEDS = tuple(range(16))
PERTURB_TEST_SEEDS = tuple(range(1000, 1004))


def import_controlgym():
    """Import ControlGym without letting it change the process's warning filters."""
    try:
        with warnings.catch_warnings():  # restores warnings.filters on exit: h2hinf.py sets "error"
            import controlgym
    except ImportError as e:
        raise MissingExtraError(
            f"the ControlGym tasks need controlgym=={SUITE_VERSION}, which is not importable here ({e}); "
            f"install it with {INSTALL_HINT}") from e
    return controlgym


def _make_base(cg_id: str, seed: int | None):
    cg = import_controlgym()
    kwargs: dict[str, Any] = dict(action_limit=ACTION_LIMIT, observation_limit=OBSERVATION_LIMIT, seed=seed)
    if cg_id in ("convection_diffusion_reaction", "wave", "schrodinger"):
        kwargs.update(PDE_KWARGS)
    with warnings.catch_warnings():  # importlib.resources.path is deprecated on 3.11; never let it raise
        warnings.simplefilter("ignore", DeprecationWarning)
        return cg.make(cg_id, **kwargs)


class _IsotropicFastRNG:
    """A ``np.random.Generator`` stand-in for controlgym's ``env.rng``: ``multivariate_normal`` with a diagonal
    covariance is drawn as ``mean + sqrt(diag) * standard_normal`` (the same distribution, without the
    O(n^3) SVD numpy does per call, which dominated the PDEs' step time); everything else is delegated."""

    def __init__(self, rng: np.random.Generator):
        self._rng = rng

    def __getattr__(self, name):
        return getattr(self._rng, name)

    def multivariate_normal(self, mean, cov, *args, **kwargs):
        cov = np.asarray(cov, np.float64)
        if not args and not kwargs and cov.ndim == 2 and cov.shape[0] == cov.shape[1]:
            d = np.diag(cov)
            if np.all(d >= 0) and np.count_nonzero(cov) == np.count_nonzero(d):
                return np.asarray(mean, np.float64) + np.sqrt(d) * self._rng.standard_normal(d.shape[0])
        return self._rng.multivariate_normal(mean, cov, *args, **kwargs)


class ControlGymEnv(gym.Env):
    """A ControlGym system behind the Gymnasium API, with bounded float32 spaces."""

    def __init__(self, cg_id: str, *, seed: int | None = None):
        self.cg_id = cg_id
        self.system_key: tuple | None = None  # identifies (A, B) for the demonstrator's gain cache
        self.base = base = _make_base(cg_id, seed)
        base.rng = _IsotropicFastRNG(np.random.default_rng(seed))
        self.n_state, self.n_action, self.n_observation = base.n_state, base.n_action, base.n_observation
        self.episode_length = int(base.n_steps)
        self.observation_space = gym.spaces.Box(-OBSERVATION_LIMIT, OBSERVATION_LIMIT, (self.n_observation,),
                                                np.float32)
        self.action_space = gym.spaces.Box(-ACTION_LIMIT, ACTION_LIMIT, (self.n_action,), np.float32)

    @property
    def state(self) -> np.ndarray:
        """The true state (privileged; the agent sees ``C x`` plus noise)."""
        return np.array(self.base.state, np.float64)

    @staticmethod
    def _obs(y) -> np.ndarray:
        y = np.nan_to_num(np.asarray(y, np.float64), nan=OBSERVATION_LIMIT, posinf=OBSERVATION_LIMIT,
                          neginf=-OBSERVATION_LIMIT)
        return np.clip(y, -OBSERVATION_LIMIT, OBSERVATION_LIMIT).astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        state = None if not options or options.get("state") is None else np.asarray(options["state"], np.float64)
        if seed is not None:
            self.base.rng = _IsotropicFastRNG(np.random.default_rng(seed))
        obs, _ = self.base.reset(seed=None, state=state)
        return self._obs(obs), {"state": self.state}

    def step(self, action):
        u = np.clip(np.asarray(action, np.float64).reshape(self.n_action), -ACTION_LIMIT, ACTION_LIMIT)
        with np.errstate(over="ignore", invalid="ignore"):
            obs, reward, time_up, diverged, info = self.base.step(u)
        # controlgym reports its time limit as `terminated` and an out-of-bounds reward as `truncated`
        reward = float(reward)
        if not np.isfinite(reward):
            reward, diverged = -np.finfo(np.float32).max, True
        info = {"state": self.state, **{k: v for k, v in info.items() if k != "state"}}
        return self._obs(obs), reward, bool(diverged), bool(time_up) and not diverged, info


# ---------------------------------------------------------------------------------------------- demonstrator
def lqr_gain(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, S: np.ndarray | None = None,
             *, iterations: int = 5000, tol: float = 1e-10) -> tuple[np.ndarray, str]:
    """Gain K of u = -K x minimising sum x'Qx + u'Ru + 2x'Su under x' = Ax + Bu; returns (K, method).

    scipy's Schur-based Riccati solver first; where it fails (modes no actuator reaches on the unit circle, e.g.
    the unitary Schrodinger dynamics) the slightly discounted problem, then value iteration on the Riccati
    difference equation. ``R + B'PB`` is inverted with a pseudo-inverse where it is singular."""
    import scipy.linalg  # here, so importing flowdpt stays cheap

    n, m = B.shape
    S = np.zeros((n, m)) if S is None else S

    def gain_of(P, gamma):
        M, N = R + gamma * B.T @ P @ B, gamma * B.T @ P @ A + S.T
        try:
            return np.linalg.solve(M, N) if np.linalg.cond(M) < 1e12 else np.linalg.pinv(M) @ N
        except np.linalg.LinAlgError:
            return np.linalg.pinv(M) @ N

    for gamma in (1.0, 0.9999, 0.999, 0.99):  # gamma < 1: the problem of (sqrt(gamma) A, sqrt(gamma) B)
        g = np.sqrt(gamma)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                P = scipy.linalg.solve_discrete_are(g * A, g * B, Q, R, s=S)
        except (np.linalg.LinAlgError, ValueError):
            continue
        if np.all(np.isfinite(P)):
            return gain_of(P, gamma), "dare" if gamma == 1.0 else f"dare-discount-{gamma:g}"
    P = Q.copy()
    for _ in range(iterations):
        P_new = Q + A.T @ P @ A - (A.T @ P @ B + S) @ gain_of(P, 1.0)
        P_new = 0.5 * (P_new + P_new.T)
        done = np.max(np.abs(P_new - P)) <= tol * max(1.0, np.max(np.abs(P)))
        P = P_new
        if done:
            break
    return gain_of(P, 1.0), "riccati-iteration"


def closed_loop_radius(A: np.ndarray, B: np.ndarray, K: np.ndarray) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(A - B @ K))))


def system_matrices(base) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    n, m = base.n_state, base.n_action
    Q, R, S = (getattr(base, k, None) for k in "QRS")
    return (np.asarray(base.A, np.float64), np.asarray(base.B2, np.float64),
            np.eye(n) if Q is None else np.asarray(Q, np.float64),
            np.eye(m) if R is None else np.asarray(R, np.float64),
            np.zeros((n, m)) if S is None else np.asarray(S, np.float64))


_GAINS: dict[tuple, tuple[np.ndarray, str, float]] = {}  # (system key) -> (K, method, radius), per process


class LQRDemonstrator(Demonstrator):
    """u = clip(-K x) on the true state x of the env (``info["state"]``); a nonzero target state is refused."""

    def __init__(self, env: ControlGymEnv):
        self.env = env
        key = getattr(env, "system_key", None)
        entry = _GAINS.get(key)  # None is never a key: an env without one computes its gain every time
        if entry is None:
            A, B, Q, R, S = system_matrices(env.base)
            K, method = lqr_gain(A, B, Q, R, S)
            entry = (K, method, closed_loop_radius(A, B, K))
            if key is not None:
                _GAINS[key] = entry
        self.K, self.method, self.radius = entry
        target = getattr(env.base, "target_state", None)
        if target is not None and np.any(target):  # tracking it would need a steady-state feed-forward
            raise FlowDPTError(f"{env.cg_id}: nonzero target states are not supported")

    def __call__(self, observation: np.ndarray) -> np.ndarray:
        u = -self.K @ self.env.base.state
        return np.clip(u, -ACTION_LIMIT, ACTION_LIMIT).astype(np.float32)


# ---------------------------------------------------------------------------------------------- variants
def perturbed_system(A: np.ndarray, B: np.ndarray, seed: int, scale: float = PERTURB_SCALE,
                     *, Q=None, R=None, S=None, tries: int = 20) -> tuple[np.ndarray, np.ndarray, int]:
    """A seeded random variant of a discrete-time system (A, B); returns (A', B', draw).

    Every mode of A is slowed by its own factor: with A = I + V diag(l_i - 1) V^-1 (A ~ I + dt A_c),
    A' = I + V diag(s_i (l_i - 1)) V^-1 with s_i ~ U(1 - 2 scale, 1) (conjugate modes share s_i; where V is
    ill-conditioned, e.g. Jordan blocks, one s scales all modes). For s <= 1 each eigenvalue moves towards 1 along
    a chord of the unit disc, so a stable mode stays stable and an unstable one gets milder. B' = B diag(g) with
    g_j ~ U(1 - 2 scale, 1 + 2 scale), plus elementwise noise of size scale/2. A draw whose clipped-free LQR closed
    loop is not stable (radius > 1 + 1e-9) is redrawn; ``draw`` tells which draw was kept."""
    n, m = B.shape
    eye = np.eye(n)
    lam, V = np.linalg.eig(A)
    modal = np.linalg.cond(V) < 1e8
    lo = max(0.05, 1.0 - 2.0 * scale)
    for draw in range(tries):
        rng = np.random.default_rng([20261, int(seed), draw])
        s_modes = rng.uniform(lo, 1.0, n)
        if modal:
            for i in range(n):  # conjugate pairs share one factor, so A' stays real
                if lam[i].imag < 0:
                    j = int(np.argmin(np.abs(lam - np.conj(lam[i]))))
                    s_modes[i] = s_modes[j]
            A2 = eye + np.real(V @ np.diag(s_modes * (lam - 1.0)) @ np.linalg.inv(V))
        else:
            A2 = eye + s_modes[0] * (A - eye)
        gains = rng.uniform(1.0 - 2.0 * scale, 1.0 + 2.0 * scale, m)
        B2 = B * gains[None, :] * (1.0 + 0.5 * scale * rng.standard_normal(B.shape))
        if Q is None:
            return A2, B2, draw
        try:
            K, _ = lqr_gain(A2, B2, Q, R, S)
        except (np.linalg.LinAlgError, ValueError):
            continue
        if np.all(np.isfinite(K)) and closed_loop_radius(A2, B2, K) <= 1.0 + 1e-9:
            return A2, B2, draw
    raise FlowDPTError(f"no stabilisable perturbation found in {tries} draws for seed {seed}")


# ---------------------------------------------------------------------------------------------- factories
def _make_env(task: Task, seed: int | None) -> gym.Env:
    p = task.params
    env = ControlGymEnv(p["controlgym_id"], seed=seed)
    env.system_key = (p["controlgym_id"],)
    if "perturb_seed" in p:
        A, B, Q, R, S = system_matrices(env.base)
        A2, B2, draw = perturbed_system(A, B, p["perturb_seed"], p["perturb_scale"], Q=Q, R=R, S=S)
        env.base.A, env.base.B2 = A2, B2
        env.system_key = (p["controlgym_id"], p["perturb_seed"], p["perturb_scale"], draw)
    return env


def _make_demonstrator(task: Task, env: gym.Env) -> LQRDemonstrator:
    return LQRDemonstrator(env.unwrapped)


def group_of(obs_dim: int, action_dim: int) -> str:
    return f"controlgym-o{obs_dim}-a{action_dim}"


def _tasks() -> tuple[list[Task], list[Task]]:
    scores = package_json(SCORES_FILE).get("tasks", {})
    main, perturbed = [], []
    for name, (cg_id, split, obs, act, n_state, length) in SYSTEMS.items():
        if name in EXCLUDED:
            continue
        s = scores.get(f"{DOMAIN}/{name}", {})
        old = registry.reference_task(f"{DOMAIN}/{name}")
        ref = (old.reference if old is not None else None) or {}
        base = Task(name=f"{DOMAIN}/{name}", domain=DOMAIN, group=group_of(obs, act), split=split,
                    obs_dim=obs, action_dim=act, episode_length=length,
                    reward_scale=float(ref.get("reward_scale") or 1.0), episode_sparsity=5.0,
                    random_score=s.get("random_score"), demonstrator_score=s.get("demonstrator_score"),
                    params={"controlgym_id": cg_id, "n_state": n_state, "action_limit": ACTION_LIMIT,
                            "observation_limit": OBSERVATION_LIMIT, "suite": f"controlgym=={SUITE_VERSION}",
                            **(PDE_KWARGS if name.startswith("pde_") else {})},
                    aliases=(name, cg_id, f"{DOMAIN}/{cg_id}"))
        main.append(base)
        if name.startswith("pde_"):
            continue
        seeds = ([(s_, "train") for s_ in PERTURB_TRAIN_SEEDS] if split == "train" else []) + \
            [(s_, "test") for s_ in PERTURB_TEST_SEEDS]
        for seed, vsplit in seeds:
            perturbed.append(base.replace(
                name=f"{PERTURBED_DOMAIN}/{name}-s{seed:04d}", domain=PERTURBED_DOMAIN, split=vsplit,
                random_score=None, demonstrator_score=None, aliases=(), reference=None,
                params={**base.params, "perturb_seed": seed, "perturb_scale": PERTURB_SCALE, "base_task": name}))
    return main, perturbed


def _register_all() -> None:
    main, perturbed = _tasks()  # reference_task loads the authors' rows first: their reward_scale is kept
    registry.register_family(DOMAIN, main, _make_env, _make_demonstrator, extra=EXTRA, replace=True)
    registry.register_family(PERTURBED_DOMAIN, perturbed, _make_env, _make_demonstrator, extra=EXTRA, replace=True)


_register_all()
