"""Adapters for the external suites. Each module registers its family when imported and must stay cheap
to import: the suite's own package is imported only inside the env factory, which raises MissingExtraError
(naming the pip extra) when the suite is not installed."""

import json
from importlib import resources
from typing import Any

# The one install path for every suite together (docs/domains/README.md). ControlGym and CityLearn go in with
# --no-deps because their pins (gymnasium==0.29.1; pandas==1.3.5, scikit-learn==1.0.2) cannot be resolved beside
# Meta-World or on Python 3.11 (SinerGym 3.5.1, opyplus and eppy: see requirements/no-deps.txt); the `domains`
# extra brings what they really need at run time.
INSTALL_ALL = ("pip install 'flowdpt[domains]' && pip install --no-deps controlgym==1.0.0 citylearn==2.1.2 "
               "sinergym==3.5.1 opyplus==2.0.7 eppy==0.6.7 kinetix-env==3.0.2 gymnax==1.0.1")


def package_json(relpath: str) -> dict[str, Any]:
    """A JSON file shipped under flowdpt/tasks/domains/ (measured scores, goal tables); {} if absent."""
    try:
        with resources.files("flowdpt.tasks.domains").joinpath(relpath).open() as f:
            return json.load(f)
    except (FileNotFoundError, OSError, ValueError):
        return {}
