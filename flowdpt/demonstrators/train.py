"""Train a MuJoCo demonstrator with Stable-Baselines3, as the paper does (``flowdpt demonstrators train``). Every
``eval_every`` steps the actor is exported (``NumpyActor``), scored on ``eval_episodes`` episodes and, when it
beats the best, written atomically as ``<out>/<env_id>.npz`` beside ``train_log.json``; the SB3 model is saved
as ``sb3_model.zip`` for ``--resume`` (SAC's replay buffer is not: a resumed run refills it)."""
from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..atomic import atomic_path, atomic_write, file_signature, save_npz_atomic
from ..errors import FlowDPTError, MissingExtraError
from ..tasks.actor import NumpyActor
from ..tasks.base import policy_episodes


@dataclass
class Recipe:
    """Algorithm, step budget and SB3 keyword arguments for one environment."""
    algo: str = "sac"
    steps: int = 1_000_000
    kwargs: dict[str, Any] = field(default_factory=dict)
    normalize: bool = False  # VecNormalize observations (and rewards, for learning only); the stats ship with the actor


# Budgets are what the 2-core CPU machine can afford where that is enough (measured: docs/domains/mujoco.md);
# the rest keep the paper-scale 1M steps for a GPU or a longer run. gamma 0.9999 for Swimmer: its reward is
# a slow forward drift that a 0.99 horizon cannot see.
RECIPES: dict[str, Recipe] = {
    "InvertedPendulum": Recipe("sac", 30_000, {"learning_starts": 1_000}),
    "InvertedDoublePendulum": Recipe("sac", 100_000, {"learning_starts": 1_000}),
    "Reacher": Recipe("sac", 60_000, {"learning_starts": 1_000}),
    "Swimmer": Recipe("ppo", 400_000, {"gamma": 0.9999}, normalize=True),
    "Hopper": Recipe("sac", 300_000, {"learning_starts": 10_000}),
    "HalfCheetah": Recipe("sac", 200_000, {"learning_starts": 10_000}),
    "Walker2d": Recipe("ppo", 1_000_000, normalize=True),
    "Ant": Recipe("ppo", 1_000_000, normalize=True),
    "Humanoid": Recipe("sac", 1_000_000, {"learning_starts": 10_000}),  # PPO stalled near 580 here
    "HumanoidStandup": Recipe("sac", 1_000_000, {"learning_starts": 10_000}),  # PPO stalled near 91k
    "Pusher": Recipe("sac", 300_000, {"learning_starts": 10_000}),
}


def recipe_for(env_id: str) -> Recipe:
    base = env_id.split("-v")[0]
    if base not in RECIPES:
        raise FlowDPTError(f"no training recipe for {env_id!r}; known: {', '.join(sorted(RECIPES))}")
    return RECIPES[base]


def export_actor(model, action_space, obs_rms=None, clip_obs: float = 10.0) -> dict[str, np.ndarray]:
    """The deterministic actor of an SB3 SAC or PPO model as NumpyActor arrays, with VecNormalize's ``obs_rms``."""
    pol = model.policy
    if hasattr(pol, "actor") and hasattr(pol.actor, "mu"):          # SAC / TD3-style squashed actor
        linears = [m for m in pol.actor.latent_pi if hasattr(m, "weight")] + [pol.actor.mu]
        activation, squash = "relu", "tanh"
    elif hasattr(pol, "action_net"):                                 # PPO / A2C Gaussian actor
        linears = [m for m in pol.mlp_extractor.policy_net if hasattr(m, "weight")] + [pol.action_net]
        activation, squash = "tanh", "clip"
    else:
        raise FlowDPTError(f"cannot export the actor of {type(pol).__name__}")
    arrays = {"n_layers": np.array(len(linears)), "activation": np.array(activation), "squash": np.array(squash),
              "action_low": np.asarray(action_space.low, np.float32),
              "action_high": np.asarray(action_space.high, np.float32)}
    for i, m in enumerate(linears):
        arrays[f"w{i}"] = m.weight.detach().cpu().numpy().astype(np.float32)
        arrays[f"b{i}"] = m.bias.detach().cpu().numpy().astype(np.float32)
    if obs_rms is not None:
        arrays.update(obs_mean=np.asarray(obs_rms.mean, np.float64), obs_var=np.asarray(obs_rms.var, np.float64),
                      clip_obs=np.array(float(clip_obs)))
    return arrays


CHECKSUMS = "checksums.json"  # signatures (atomic.file_signature) of the pickles this program wrote there


def _read_checksums(out: Path) -> dict[str, list[str]]:
    try:
        d = json.loads((out / CHECKSUMS).read_text())
    except (OSError, ValueError):
        return {}
    return {k: [x for x in v if isinstance(x, str)] for k, v in d.items() if isinstance(v, list)} \
        if isinstance(d, dict) else {}


def _allow(path: Path, sums: list[str]) -> None:
    atomic_write(path.parent / CHECKSUMS, json.dumps({**_read_checksums(path.parent), path.name: sums}, indent=1))


def save_pickle(path: Path, write, suffix: str = ".partial") -> None:
    """Write a pickle with ``write(temp_path)`` and record its signature, so that ``--resume`` loads only what
    this user's flowdpt wrote. The new signature is allowed before the rename and the old one dropped after it:
    a kill at any point leaves the file on disk with a recorded signature."""
    with atomic_path(path, suffix=suffix) as tmp:
        write(tmp)
        new = file_signature(tmp)
        _allow(path, [new] + [x for x in _read_checksums(path.parent).get(path.name, []) if x != new][:1])
    _allow(path, [new])


def verify_pickle(path: Path) -> None:
    """Refuse to unpickle ``path`` unless its signature is one this user's flowdpt recorded when it wrote it (a
    downloaded or edited folder could hold a pickle that runs code, and a checksum file of its own)."""
    want = _read_checksums(path.parent).get(path.name)
    if not want:
        raise FlowDPTError(f"{path}: no checksum recorded for it in {path.parent / CHECKSUMS}; a pickle flowdpt "
                           f"did not write is never loaded (it could run code): remove it, or train without --resume")
    if file_signature(path) not in want:
        raise FlowDPTError(f"{path}: its signature is not the one recorded when this user's flowdpt wrote it (a "
                           f"folder from elsewhere, or an edited file); refusing to unpickle it: remove it, or train "
                           f"without --resume")


def train_demonstrator(env_id: str, out: str | Path, *, steps: int | None = None, seed: int = 0,
                       algo: str | None = None, eval_every: int = 10_000, eval_episodes: int = 5,
                       resume: bool = False, progress: bool = True) -> Path:
    """Train ``env_id`` (a Gymnasium id, e.g. ``Hopper-v4``) and return the path of the best exported actor.
    Holds ``out``'s lock: two trainings into one folder would overwrite each other's model."""
    from ..locks import exclusive
    out = Path(out)
    with exclusive(out, f"flowdpt demonstrators train {env_id}"):
        return _train_demonstrator(env_id, out, steps, seed, algo, eval_every, eval_episodes, resume, progress)


def _train_demonstrator(env_id: str, out: Path, steps: int | None, seed: int, algo: str | None, eval_every: int,
                        eval_episodes: int, resume: bool, progress: bool) -> Path:
    try:
        import gymnasium as gym
        import stable_baselines3 as sb3
        from stable_baselines3.common.callbacks import BaseCallback
    except ImportError as e:
        raise MissingExtraError(f"training a demonstrator needs Stable-Baselines3 and the suite ({e}); "
                                f"pip install 'flowdpt[train,mujoco]'") from e
    recipe = recipe_for(env_id)
    algo = (algo or recipe.algo).lower()
    if algo not in ("sac", "td3", "ppo"):
        raise FlowDPTError(f"algo must be sac, td3 or ppo, got {algo!r}")
    steps = int(steps or recipe.steps)
    best_path, log_path, zip_path = out / f"{env_id}.npz", out / "train_log.json", out / "sb3_model.zip"
    norm_path = out / "vec_normalize.pkl"
    env, eval_env = gym.make(env_id), gym.make(env_id)
    action_space = env.action_space
    if recipe.normalize:
        from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize
        venv = DummyVecEnv([lambda: gym.make(env_id)])
        if resume and norm_path.exists():
            verify_pickle(norm_path)
            env = VecNormalize.load(str(norm_path), venv)
        else:
            # the return normaliser must share the algorithm's discount
            env = VecNormalize(venv, norm_obs=True, norm_reward=True, gamma=float(recipe.kwargs.get("gamma", 0.99)))
    cls = {"sac": sb3.SAC, "td3": sb3.TD3, "ppo": sb3.PPO}[algo]
    kwargs = dict(recipe.kwargs) if algo == recipe.algo else {}
    if resume and zip_path.exists():
        verify_pickle(zip_path)
        model = cls.load(zip_path, env=env, device="cpu")
        log = json.loads(log_path.read_text()) if log_path.exists() else {"evals": []}
    else:
        model = cls("MlpPolicy", env, seed=seed, device="cpu", verbose=0, **kwargs)
        log = {"env_id": env_id, "algo": algo, "seed": seed, "budget_steps": steps, "kwargs": kwargs,
               "recipe": asdict(recipe), "evals": []}
    best = max((e["mean_return"] for e in log["evals"]), default=-np.inf)
    t0 = time.perf_counter()

    class _Eval(BaseCallback):
        def _on_step(self) -> bool:
            nonlocal best
            if self.num_timesteps % eval_every and self.num_timesteps != steps:
                return True
            vec = self.model.get_vec_normalize_env()
            arrays = export_actor(self.model, action_space, vec.obs_rms if vec is not None else None,
                                  vec.clip_obs if vec is not None else 10.0)
            rets = [e.ret for e in policy_episodes(eval_env, NumpyActor(arrays), eval_episodes, seed=10_000)]
            mean = float(np.mean(rets))
            log["evals"].append({"steps": int(self.num_timesteps), "mean_return": mean, "std": float(np.std(rets)),
                                 "minutes": (time.perf_counter() - t0) / 60})
            if mean > best:
                best = mean
                arrays.update(env_id=np.array(env_id), algo=np.array(algo), seed=np.array(seed),
                              trained_steps=np.array(self.num_timesteps), eval_return=np.array(mean))
                save_npz_atomic(best_path, arrays)
                log["best"] = {"steps": int(self.num_timesteps), "mean_return": mean}
            save_pickle(zip_path, self.model.save, ".partial.zip")  # SB3 adds .zip to a name without it
            if vec is not None:
                save_pickle(norm_path, lambda tmp: vec.save(str(tmp)))
            atomic_write(log_path, json.dumps(log, indent=1))
            if progress:
                print(f"{env_id} {self.num_timesteps:>8d} steps: return {mean:.1f} (best {best:.1f}), "
                      f"{(time.perf_counter() - t0) / 60:.1f} min", flush=True)
            return True

    remaining = steps - int(model.num_timesteps)
    if remaining > 0:
        model.learn(total_timesteps=remaining, callback=_Eval(), reset_num_timesteps=False, progress_bar=False)
    if not best_path.exists():
        raise FlowDPTError(f"{env_id}: no evaluation ran (steps {steps} < eval_every {eval_every}?)")
    return best_path
