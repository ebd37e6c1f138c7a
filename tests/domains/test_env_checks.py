"""Every suite passes Gymnasium's ``check_env``, and its env repeats exactly: one task of each suite (Kinetix's
is in ``test_kinetix.py``, which runs last), skipped where the suite's package is missing. The determinism
check compares the env ``check_env`` used with a fresh one over one seeded action sequence
(``envcheck.check_task_env``). The full table, with longer sequences and a second process, is
``tests/reliability/check_envs.py``."""
from __future__ import annotations

import pytest

from envcheck import check_task_env, first_difference, rollout
from flowdpt.tasks import get_task

# (task, the modules its suite needs, steps, whether check_env runs: its dozen resets are a dozen EnergyPlus
# runs for SinerGym, minutes, so that one is checked by tests/reliability/check_envs.py only)
CASES = [
    ("point-goal/angle-000.0", (), 100, True),
    ("linear-lqr/sys-000", (), 100, True),
    ("detour/angle-000.0", (), 100, True),
    ("industrial_benchmark/industrial-benchmark-0-v1", ("industrial_benchmark_python.IDS",), 100, True),
    ("controlgym/aircraft_1", ("controlgym",), 100, True),
    ("mujoco/Hopper-v4", ("mujoco", "gymnasium.envs.mujoco"), 100, True),
    ("metaworld/reach-v3", ("metaworld",), 50, True),
    ("citylearn/2022_phase_1_task_00", ("citylearn.citylearn",), 20, True),
    ("metadrive/def_S", ("metadrive",), 20, True),
    ("sinergym/5zone-hot_sep", ("pyenergyplus.api", "sinergym"), 20, False),
]


@pytest.mark.parametrize("name, modules, steps, api", CASES, ids=[c[0].split("/")[0] for c in CASES])
def test_check_env_passes_and_a_seeded_run_repeats(name, modules, steps, api, no_network):
    for m in modules:
        pytest.importorskip(m)
    res = check_task_env(name, steps=steps, api=api)
    assert res.api in ("ok", None), res.api
    assert res.deterministic, f"{name}: a seeded run did not repeat ({res.difference})"


def test_the_determinism_check_sees_a_difference():
    """Another reset seed (another start) or another task (other dynamics: the same start, then apart) is
    reported, with where."""
    def run(task: str, seed: int) -> list:
        return rollout(get_task(task).make_env(0), seed, 30)
    same = run("linear-lqr/sys-000", 0)
    assert first_difference(same, run("linear-lqr/sys-000", 0)) == ""
    assert first_difference(same, run("linear-lqr/sys-000", 1)) == "the reset at transition 0"
    assert first_difference(same, run("linear-lqr/sys-001", 0)).startswith("transition 1: observation")
