#!/usr/bin/env python
"""Gymnasium's ``check_env`` and a determinism check for one task of every suite, as a table.

    python tests/reliability/check_envs.py --steps 300

Each task runs in its own process (MetaDrive allows one engine per process, JAX and EnergyPlus are best kept
apart): ``check_env`` (``skip_render_check``), then one seeded action sequence of ``--steps`` steps on the env
``check_env`` used and on a fresh env, compared bit for bit (``tests/domains/envcheck.py``). A second process,
with another ``PYTHONHASHSEED``, runs the sequence again on a fresh env: "across processes" compares the two
processes' rollouts (evaluation and collection run envs in worker processes). A suite whose package is missing
is listed as skipped. The CI subset is ``tests/domains/test_env_checks.py`` and the Kinetix case in
``tests/domains/test_kinetix.py``.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path[:0] = [str(REPO), str(REPO / "tests" / "domains")]

# one task per suite (and the second family of the adapters that register two)
TASKS = ["point-goal/angle-000.0", "linear-lqr/sys-000", "detour/angle-000.0",
         "industrial_benchmark/industrial-benchmark-0-v1", "controlgym/aircraft_1",
         "controlgym-perturbed/aircraft_1-s1000", "mujoco/Hopper-v4", "mujoco/Hopper-v4-gravity-0.9x",
         "metaworld/reach-v3", "metaworld-ml1/reach-v3", "citylearn/2022_phase_1_task_00", "metadrive/def_S",
         "sinergym/5zone-hot_sep", "kinetix/s-h0-weak-thrust-v1"]


def _one(name: str, steps: int, api: bool) -> None:
    """Worker: check one task, print one JSON line (the check and the fresh rollout's digest)."""
    import envcheck
    from flowdpt.errors import MissingExtraError
    from flowdpt.tasks import get_task
    t0 = time.time()
    try:
        res = envcheck.check_task_env(name, steps=steps, api=api)
    except MissingExtraError as e:
        print(json.dumps({"task": name, "skipped": str(e).splitlines()[0]}))
        return
    env = get_task(name).make_env(0)
    try:
        dig = envcheck.digest(envcheck.rollout(env, 0, steps))
    finally:
        env.close()
    print(json.dumps({**asdict(res), "digest": dig, "seconds": round(time.time() - t0, 1)}))


def _run(name: str, steps: int, api: bool, hash_seed: str) -> dict:
    env = {**os.environ, "PYTHONHASHSEED": hash_seed}
    p = subprocess.run([sys.executable, __file__, "--one", name, "--steps", str(steps)] + ([] if api else ["--no-api"]),
                       capture_output=True, text=True, env=env, timeout=3600)
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("{")]
    if p.returncode or not lines:
        tail = (p.stderr.strip().splitlines() or ["(no output)"])[-1]
        return {"task": name, "error": f"exit {p.returncode}: {tail[:160]}"}
    return json.loads(lines[-1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--tasks", default=",".join(TASKS), help="comma-separated task names")
    ap.add_argument("--one", help=argparse.SUPPRESS)
    ap.add_argument("--no-api", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.one:
        _one(a.one, a.steps, not a.no_api)
        return 0
    rows, bad = [], 0
    for name in a.tasks.split(","):
        first = _run(name, a.steps, True, "1")
        if "skipped" in first or "error" in first:
            rows.append({"task": name, "check_env": "skipped" if "skipped" in first else "error",
                         "in one process": (first.get("skipped") or first.get("error"))[:80]})
            bad += "error" in first
            print(rows[-1], flush=True)
            continue
        second = _run(name, a.steps, False, "2")
        across = second.get("digest") == first["digest"]
        det = first["deterministic"] and across
        bad += not (first["api"] == "ok" and det)
        rows.append({"task": name, "check_env": first["api"], "deterministic": "yes" if det else "no",
                     "in one process": "same" if first["deterministic"] else first["difference"],
                     "across processes": "same" if across else "differ", "s": first["seconds"]})
        print(rows[-1], flush=True)
    from flowdpt.console import print_table
    print_table(rows, ["task", "check_env", "deterministic", "in one process", "across processes", "s"])
    print(f"{len(rows)} tasks, {a.steps} steps each; {bad} failing (check_env failed, or a seeded run did not repeat)")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
