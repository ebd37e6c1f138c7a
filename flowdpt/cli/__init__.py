"""The ``flowdpt`` command line. Each command group lives in a module of its own that registers its subparsers
through ``add(subparsers)``; a command's implementation (and torch) is imported only when that command runs."""
from __future__ import annotations

import argparse
import sys
from typing import Sequence

from ..errors import FlowDPTError
from . import data, demonstrators, evaluation, experiments, interop, model

# the order of `flowdpt --help`: the pipeline first, then the tools
GROUPS = (data, model, evaluation, experiments, demonstrators, interop)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="flowdpt", description="The ``flowdpt`` command line: tasks, collect, data, "
                                "model, train, eval, analyze, reproduce, ablate, demo, demonstrators, convert.")
    p.add_argument("--plugin", action="append", help="import this module first (it may register task families)")
    sub = p.add_subparsers(dest="cmd", required=True)
    for group in GROUPS:
        group.add(sub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command; a FlowDPTError becomes one ``flowdpt: error:`` line and exit status 2."""
    args = build_parser().parse_args(argv)
    try:
        from ..tasks import load_plugins
        load_plugins(args.plugin or ())  # also $FLOWDPT_PLUGINS and entry points, for every command
        return int(args.fn(args) or 0)
    except FlowDPTError as e:
        print(f"flowdpt: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("flowdpt: interrupted", file=sys.stderr)
        return 130
