"""Where flowdpt's environments differ from those the authors' checkpoint was trained on, per domain (REFERENCE.md
§4, docs/domains/*.md; in full in docs/INTEROP.md). ``flowdpt eval`` prints a converted checkpoint's line per
task: the weights convert exactly, but an env that shows the model other numbers is a different task to it."""
from __future__ import annotations

from typing import Any, Mapping

DOMAIN_DIFFERENCES: dict[str, str] = {
    "mujoco": "same v4 envs and 11 groups (obs/act dims and order as gymnasium v4); Pusher-v4 needs mujoco<3 "
              "(use mujoco/Pusher-v5); our demonstrators differ, so scores are ours",
    "metaworld": "v3 envs, the authors used v2 (a fork on MuJoCo 2.1): 39/4 dims and goal hidden (last 3 obs "
                 "zero) as theirs, but v3 changed rewards and physics; goals come from seeded tables, not their "
                 "global-RNG draw; scores not comparable one to one",
    "controlgym": "action is the control only (theirs appended the disturbance), so groups and action dims "
                  "differ (controlgym-o*-a*, not linear-*/pde-8-10); PDE envs use 8 actuators",
    "citylearn": "CityLearn 2.1.2 (theirs 2.3.0), same 2022 data; observations raw, theirs clipped to an "
                 "unpublished stored space",
    "industrial_benchmark": "same 6-dim obs, 3-dim action, 250-step episodes and reward/100; seeded per "
                            "reset (theirs ignored seeds)",
    "metadrive": "275-dim lidar obs with their obs[10], obs[15] -> 1 - x correction; MetaDrive 0.4.3 (theirs "
                 "patched 85e5dadc): one fixed scene per task, def_S/cones_S fixed to map seed 0",
    "sinergym": "SinerGym 3.5.1 default variables and reward (theirs unpublished; 5zone 17 / warehouse 22 obs), "
                "fixed per-building normalisation (theirs a running one); returns on another scale",
    "humenv": "no flowdpt env: catalogued for metadata only",
    "kinetix": "no flowdpt env: catalogued for metadata only",
    "bidexhands": "no flowdpt env (Isaac Gym): catalogued for metadata only",
}


def layout_warning(task: str, meta: Mapping[str, Any]) -> str | None:
    """The warning for ``task`` of a converted checkpoint; None for a domain not the authors' (built-in families)."""
    domain = meta.get("domain")
    if domain not in DOMAIN_DIFFERENCES:
        from ..data.catalog import catalog_task
        if (cat := catalog_task(task)) is None:  # no warning here; the evaluation names the task
            return None
        domain = cat.domain
    text = DOMAIN_DIFFERENCES.get(domain)
    return f"{task}: the authors' weights, flowdpt's {domain} env: {text}" if text else None
