"""Build the Meta-World goal tables (ML45(seed=0) goals; ML1(<class>, seed=0) held-out goals) with the installed
metaworld and write them as package data, flowdpt/tasks/domains/metaworld_goals.json.

    python scripts/build_metaworld_goals.py [--out PATH]

Without the package-data file, flowdpt builds the same tables on first use (about 90 s) and caches them under
~/.cache/flowdpt/metaworld-<version>/.
"""
import argparse
import json
import time
from pathlib import Path

import flowdpt.tasks.domains.metaworld as mw

ap = argparse.ArgumentParser()
ap.add_argument("--out", default=str(Path(mw.__file__).with_name(mw.GOALS_FILE)))
args = ap.parse_args()
t0 = time.perf_counter()
tables = mw.build_goal_tables()
Path(args.out).write_text(json.dumps(tables, separators=(",", ":")) + "\n")
n45 = sum(len(v) for v in tables["ml45"].values())
n1 = sum(len(v) for v in tables["ml1-test"].values())
print(f"wrote {args.out}: {n45} ML45 goals, {n1} ML1 held-out goals, metaworld {tables['metaworld_version']}, "
      f"{time.perf_counter() - t0:.1f} s, {Path(args.out).stat().st_size / 1e3:.0f} kB")
