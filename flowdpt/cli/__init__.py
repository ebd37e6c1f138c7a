"""The ``flowdpt`` command line: each command group's module registers its subparsers (``add``); a command's
implementation (and torch) is imported only when it runs."""
from __future__ import annotations

import argparse
import sys
from typing import Sequence

from ..errors import FlowDPTError
from . import data, demonstrators, evaluation, experiments, interop, model

# the order of `flowdpt --help`: the pipeline first, then the tools
GROUPS = (data, model, evaluation, experiments, demonstrators, interop)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="flowdpt", description="flowdpt: collect learning histories, train the "
                                "in-context transformer, evaluate it on held-out tasks.")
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
