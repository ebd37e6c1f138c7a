"""Adapters for the external suites. Each module registers its family when imported and must stay cheap
to import: the suite's own package is imported only inside the env factory, which raises MissingExtraError
(naming the pip extra) when the suite is not installed."""

import json
from importlib import resources
from typing import Any


def package_json(relpath: str) -> dict[str, Any]:
    """A JSON file shipped under flowdpt/tasks/domains/ (measured scores, goal tables); {} if absent."""
    try:
        with resources.files("flowdpt.tasks.domains").joinpath(relpath).open() as f:
            return json.load(f)
    except (FileNotFoundError, OSError, ValueError):
        return {}
