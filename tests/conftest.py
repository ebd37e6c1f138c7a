"""Shared fixtures for the data-half tests.

* The index/stats cache lives in a per-session temp dir (``FLOWDPT_CACHE``), never in ``~/.cache``; the env var
  is set in ``os.environ`` so CLI subprocesses inherit it too.
* ``collected``: a small dataset made by the real CLI (``flowdpt collect``), once per session.
* ``handmade``: a dataset written by hand with h5py in the authors' layout (``demonstrator_actions`` /
  ``expert_action`` keys, ``"start-end"`` groups with inclusive ends and a short last group, uneven episodes,
  bare metadata JSON). Observations encode (task, file, step) so every sampled row can be traced back.
"""
from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
# Test this checkout, whatever `pip install -e` last pointed the installed `flowdpt` at (in-process and in
# CLI subprocesses alike).
if sys.path[0] != str(REPO):
    sys.path.insert(0, str(REPO))

def pytest_collection_modifyitems(items):
    """The Kinetix tests run last: JAX starts threads in this process, and a later os.fork() (a DataLoader's or
    a test's own workers) could deadlock on a lock one of them holds, as JAX warns."""
    items.sort(key=lambda item: "test_kinetix.py" in item.nodeid)  # stable: the rest keep their order


# ------------------------------------------------------------------------------------------------ env
@pytest.fixture
def no_network(monkeypatch):
    """Any attempt to open a connection fails the test: suites must run from what is installed."""
    def refuse(*a, **k):
        raise AssertionError("a network connection was attempted")
    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)


def assert_import_is_cheap(task_names: list[str], suite_modules: list[str]) -> None:
    """In a fresh interpreter, looking tasks up must import none of ``suite_modules`` (suites load only when
    an env is made)."""
    code = (f"import sys; from flowdpt.tasks import get_task; [get_task(n) for n in {task_names!r}]; "
            f"bad = [m for m in {suite_modules!r} if m in sys.modules]; assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


@pytest.fixture(scope="session", autouse=True)
def flowdpt_cache(tmp_path_factory):
    """Point the index cache at a temp dir for the whole session (and for CLI subprocesses)."""
    d = tmp_path_factory.mktemp("flowdpt-cache")
    # JAX's compilation cache too (Kinetix): every run compiles as on a fresh machine, and ~/.cache stays clean
    new = {"FLOWDPT_CACHE": str(d), "FLOWDPT_JAX_CACHE": str(d / "jax")}
    old = {k: os.environ.get(k) for k in new}
    os.environ.update(new)
    yield d
    for k, v in old.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


def cli_cmd() -> list[str]:
    """The `flowdpt` console script's own entry (flowdpt.cli:main), run from this checkout (see cli_env)."""
    return [sys.executable, "-c", "import sys; from flowdpt.cli import main; sys.exit(main())"]


def cli_env(extra: dict | None = None) -> dict:
    env = dict(os.environ)
    env.update(extra or {})
    env["PYTHONPATH"] = os.pathsep.join([str(REPO)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    return env


def _run(args, env_extra=None, timeout=240, check=None):
    env = cli_env(env_extra)
    p = subprocess.run(cli_cmd() + [str(a) for a in args], capture_output=True, text=True, env=env,
                       timeout=timeout, cwd=str(REPO))
    if check is not None and p.returncode != check:
        raise AssertionError(f"flowdpt {' '.join(map(str, args))} exited {p.returncode}, expected {check}\n"
                             f"stdout:\n{p.stdout}\nstderr:\n{p.stderr}")
    return p


@pytest.fixture(scope="session")
def run_cli():
    """Run the real ``flowdpt`` command in a subprocess: ``run_cli(args, env_extra=None, check=rc)``."""
    return _run


# ------------------------------------------------------------------------------- collected by the CLI
COLLECT_PATTERN = "point-goal/angle-00*,linear-lqr/sys-00[02]"
COLLECT_EPISODES = 50


@dataclass
class Collected:
    root: Path
    stdout: str
    stderr: str
    tasks: list[str]
    episodes: int


@pytest.fixture(scope="session")
def collected(tmp_path_factory, flowdpt_cache) -> Collected:
    root = tmp_path_factory.mktemp("collected") / "ds"
    p = _run(["collect", "--tasks", COLLECT_PATTERN, "--out", root, "--episodes", COLLECT_EPISODES,
              "--workers", 2, "--score-episodes", 20], check=0)
    from flowdpt.tasks import select_tasks
    names = [t.name for t in select_tasks(COLLECT_PATTERN)]
    return Collected(root, p.stdout, p.stderr, names, COLLECT_EPISODES)


# ----------------------------------------------------------------------------- written by hand (h5py)
def episode_steps(n: int, rng: np.random.Generator, lo: int = 3, hi: int = 60) -> np.ndarray:
    """step_num for ``n`` transitions cut into episodes of uneven random length (the last one truncated)."""
    out, t = [], 0
    while t < n:
        k = int(rng.integers(lo, hi + 1))
        out.append(np.arange(min(k, n - t)))
        t += k
    return np.concatenate(out).astype(np.int32)


def write_authors_file(path: Path, arrays: dict[str, np.ndarray], group_sizes, demo_key: str,
                       shuffle_creation: bool = True, rng: np.random.Generator | None = None) -> list[str]:
    """Write one history the way the authors' release does, with h5py only (no flowdpt code).

    ``group_sizes``: an int (fixed size, last group short) or a list of sizes. Returns the group names."""
    n = len(arrays["proprio_observation"])
    if isinstance(group_sizes, int):
        bounds = [(s, min(s + group_sizes, n)) for s in range(0, n, group_sizes)]
    else:
        edges = np.concatenate([[0], np.cumsum(group_sizes)])
        assert edges[-1] == n
        bounds = list(zip(edges[:-1].tolist(), edges[1:].tolist()))
    order = list(range(len(bounds)))
    if shuffle_creation:
        (rng or np.random.default_rng(0)).shuffle(order)
    names = []
    with h5py.File(path, "w") as f:
        for i in order:
            s, e = bounds[i]
            g = f.create_group(f"{s}-{e - 1}")  # end inclusive
            for k, v in arrays.items():
                g.create_dataset(demo_key if k == "demonstrator_action" else k, data=v[s:e])
        names = [f"{s}-{e - 1}" for s, e in bounds]
    return names


@dataclass
class HandTask:
    name: str
    tid: int                 # task id encoded in the observations
    obs_dim: int
    act_dim: int
    meta: dict
    dir: Path
    files: list[dict] = field(default_factory=list)  # per file: path, arrays (observation, action, ...)

    def all_obs(self) -> np.ndarray:
        return np.concatenate([f["observation"] for f in self.files]).astype(np.float64)


@dataclass
class Handmade:
    root: Path
    tasks: dict[str, HandTask]


def encode(tid: int, fid: int, n: int, obs_dim: int, act_dim: int, steps: np.ndarray, rng) -> dict:
    """Arrays whose rows say where they come from: obs[:,0] = step g, obs[:,1] ~ 1000*tid + 100*fid."""
    g = np.arange(n, dtype=np.float64)
    obs = rng.normal(size=(n, obs_dim))
    obs[:, 0] = g
    obs[:, 1] = 1000 * tid + 100 * fid + rng.uniform(-0.2, 0.2, n)
    act = rng.uniform(-1, 1, size=(n, act_dim))
    act[:, 0] = g + 0.25
    act[:, 1] = 10 * tid + fid
    demo = rng.uniform(-1, 1, size=(n, act_dim))
    demo[:, 0] = -g - 0.5
    rew = 0.001 * g + 10 * tid + fid
    return {"observation": obs.astype(np.float32), "action": act.astype(np.float32),
            "reward": rew.astype(np.float32), "step_num": steps.astype(np.int32),
            "demonstrator_action": demo.astype(np.float32)}


def decode(raw_obs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(task id, file id, step) of (un-normalised) observation rows made by ``encode``."""
    raw_obs = np.atleast_2d(raw_obs)
    code = np.rint(raw_obs[:, 1] / 100.0).astype(int)
    return code // 10, code % 10, np.rint(raw_obs[:, 0]).astype(int)


HAND_CONTEXT_LEN = 32


@pytest.fixture(scope="session")
def handmade(tmp_path_factory) -> Handmade:
    root = tmp_path_factory.mktemp("handmade") / "data"
    rng = np.random.default_rng(1234)
    specs = [
        # (task name, tid, dir, obs, act, metadata extras, [(length, group_sizes, demo_key), ...])
        ("Hopper-v4", 1, "DPTDataset/mujoco/hopper_v4", 11, 3, {},
         [(1300, 128, "demonstrator_actions"), (700, [250, 250, 200], "expert_action")]),
        ("handmade/task-b", 2, "handmade/task-b", 4, 2, {"group_name": "hand"},
         [(900, 100, "demonstrator_actions")]),
        ("handmade/task-c", 3, "handmade/task-c", 4, 2, {"group_name": "hand", "reward_scale": 2.5},
         [(600, 256, "expert_action"), (20, 10, "demonstrator_actions")]),  # 2nd file shorter than a window
        ("handmade/task-d", 4, "handmade/task-d", 4, 2, {"group_name": "hand", "type": "test"},
         [(500, 200, "demonstrator_actions")]),
    ]
    tasks = {}
    for name, tid, rel, od, ad, extra, files in specs:
        d = root / rel
        d.mkdir(parents=True)
        meta = {"task_name": name, "observation_shape": {"proprio": [od]}, "action_dim": ad,
                "action_type": "continuous", **extra}
        (d / f"{d.name}.json").write_text(json.dumps(meta))
        ht = HandTask(name, tid, od, ad, meta, d)
        for fid, (n, gs, key) in enumerate(files):
            arr = encode(tid, fid, n, od, ad, episode_steps(n, rng), rng)
            p = d / f"traj_{fid:02d}.h5"
            groups = write_authors_file(p, {"proprio_observation": arr["observation"], "action": arr["action"],
                                            "reward": arr["reward"], "step_num": arr["step_num"],
                                            "demonstrator_action": arr["demonstrator_action"]}, gs, key, rng=rng)
            ht.files.append({"path": p, "groups": groups, "demo_key": key, **arr})
        tasks[name] = ht
    return Handmade(root, tasks)


# ------------------------------------------------------------------------- model half (issue 3) fixtures
# A model small enough for a 2-core CPU: every model-half test builds on these sizes.
TINY_MODEL = dict(n_layers=2, n_heads=2, d_model=32, d_ff=64, obs_emb=15, act_emb=15, rew_emb=2, context_len=32)


def tiny_train_config(root, out_dir, **overrides):
    """A TrainConfig for the tiny model on ``root`` (fp32 on CPU, no progress-bar dependence)."""
    from flowdpt.model import ModelConfig
    from flowdpt.training import DataConfig, OptimConfig, TrainConfig
    model = overrides.pop("model", {})
    optim = overrides.pop("optim", {})
    data = overrides.pop("data", {})
    kw = dict(batch_size=8, steps=30, seed=3, out_dir=str(out_dir), save_every=10, keep_checkpoints=2,
              log_every=5, device="cpu", precision="fp32")
    kw.update(overrides)
    return TrainConfig(model=ModelConfig(**{**TINY_MODEL, **model}),
                       data=DataConfig(**{"root": str(root), **data}),
                       optim=OptimConfig(**{"lr": 3e-3, "warmup_ratio": 0.1, "weight_decay": 0.01, **optim}), **kw)


@dataclass
class TinyRun:
    out: Path          # run directory (metrics.jsonl, checkpoints/)
    ckpt: Path         # final checkpoint directory
    data: Path         # the dataset it was trained on (the ``collected`` fixture)
    config: object     # the TrainConfig


@pytest.fixture(scope="session")
def tiny_run(collected, tmp_path_factory) -> TinyRun:
    """The tiny model trained for 30 steps by the real Trainer on the ``collected`` dataset (training tasks:
    two point-goal and two linear-lqr tasks, so two groups), once per session."""
    from flowdpt.training import train
    out = tmp_path_factory.mktemp("tiny-run") / "run"
    cfg = tiny_train_config(collected.root, out)
    ckpt = train(cfg, progress=False)
    return TinyRun(out, Path(ckpt), collected.root, cfg)
