"""Regenerate flowdpt/tasks/reference_tasks.csv from the study of the authors' task YAMLs.

Run once by maintainers: python tools/extract_reference_tasks.py ../shared/spec/REFERENCE.md
The CSV is shipped as package data so that users never need the study itself.
"""
import csv
import re
import sys
from pathlib import Path

DOMAINS = {"4.1": "mujoco", "4.2": "metaworld", "4.3": "industrial_benchmark", "4.4": "bidexhands",
           "4.5": "citylearn", "4.6": "controlgym", "4.7": "humenv", "4.8": "kinetix", "4.9": "metadrive",
           "4.10": "sinergym"}
# Standard observation/action sizes, where the reference's environments fix them (gymnasium v4 MuJoCo,
# Meta-World 39/4, Industrial Benchmark 6/3).
MUJOCO_V4_DIMS = {"Ant-v4": (27, 8), "HalfCheetah-v4": (17, 6), "Hopper-v4": (11, 3), "Humanoid-v4": (376, 17),
                  "HumanoidStandup-v4": (376, 17), "InvertedDoublePendulum-v4": (11, 1),
                  "InvertedPendulum-v4": (4, 1), "Pusher-v4": (23, 7), "Reacher-v4": (11, 2),
                  "Swimmer-v4": (8, 2), "Walker2d-v4": (17, 6)}


def main(src: str, dst: str) -> None:
    rows, domain, header = [], None, None
    for line in Path(src).read_text().splitlines():
        m = re.match(r"^### (4\.\d+) ", line)
        if m:
            domain, header = DOMAINS.get(m.group(1)), None
            continue
        if line.startswith("## ") and not line.startswith("## 4."):
            domain = None
        if domain is None or not line.startswith("|"):
            continue
        cells = [c.strip().strip("*") for c in line.strip("|").split("|")]
        if cells[0] == "task":
            header = cells
            continue
        if header != ["task", "group", "type", "rs", "es", "rand", "exp"] or set(cells[0]) <= {"-"}:
            continue
        task, group, typ, rs, es, rand, exp = cells
        obs_dim, act_dim = "", ""
        if domain == "mujoco":
            obs_dim, act_dim = MUJOCO_V4_DIMS[task]
        elif domain == "metaworld":
            obs_dim, act_dim = 39, 4
        elif domain == "industrial_benchmark":
            obs_dim, act_dim = 6, 3
        rows.append(dict(task_name=task, domain=domain, group=group,
                         split="test" if typ == "test" else "train", reward_scale=rs, episode_sparsity=es,
                         random_score=rand, expert_score=exp, obs_dim=obs_dim, action_dim=act_dim))
    with open(dst, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    print(f"{len(rows)} tasks -> {dst}")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2] if len(sys.argv) > 2 else "flowdpt/tasks/reference_tasks.csv")
