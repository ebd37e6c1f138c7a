"""``bench throughput | layouts | eval | action``: the four measurements of flowdpt.bench, one subcommand each."""
from __future__ import annotations

import argparse


def add(sub: argparse._SubParsersAction) -> None:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--device", default="auto")
    common.add_argument("--json", help="also write the numbers to this file")
    bn = sub.add_parser("bench", help="throughput, layouts' cost, evaluation speed and one checkpoint's action")
    modes = bn.add_subparsers(dest="sub", required=True)

    tp = modes.add_parser("throughput", parents=[common], help="training throughput and MFU, inference actions/s "
                                                               "against a reference-style decode")
    tp.add_argument("--quick", action="store_true")
    tp.set_defaults(fn=cmd_throughput)

    la = modes.add_parser("layouts", parents=[common], help="per-action latency and FLOPs of the paper and the "
                                                            "cached-context layouts")
    la.add_argument("--quick", action="store_true")
    la.set_defaults(fn=cmd_layouts)

    ev = modes.add_parser("eval", parents=[common], help="evaluation actions/s in real environments with this "
                                                         "checkpoint, one task at a time against batched across tasks")
    ev.add_argument("checkpoint", help="a checkpoint or run directory")
    ev.add_argument("--tasks", default="all", help="task globs, or train / test / all")
    ev.set_defaults(fn=cmd_eval)

    ac = modes.add_parser("action", parents=[common], help="load this checkpoint (peak RSS against its weights) "
                                                           "and time one online action with a full context")
    ac.add_argument("checkpoint", help="a checkpoint or run directory")
    ac.add_argument("--context", type=int, help="the context length (default: the checkpoint's)")
    ac.set_defaults(fn=cmd_action)


def cmd_throughput(a: argparse.Namespace) -> int:
    from ..bench import run_bench
    return run_bench(quick=a.quick, device=a.device, json_path=a.json)


def cmd_layouts(a: argparse.Namespace) -> int:
    from ..bench import run_bench
    return run_bench(quick=a.quick, device=a.device, json_path=a.json, layouts=True)


def cmd_eval(a: argparse.Namespace) -> int:
    from ..bench import run_bench
    return run_bench(device=a.device, json_path=a.json, eval_checkpoint=a.checkpoint, eval_tasks=a.tasks)


def cmd_action(a: argparse.Namespace) -> int:
    from ..bench import run_bench
    return run_bench(device=a.device, json_path=a.json, action_checkpoint=a.checkpoint, context=a.context)
