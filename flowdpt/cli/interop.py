"""``convert from-authors`` and ``convert to-authors``: checkpoints to and from the authors' release."""
from __future__ import annotations

import argparse


def add(sub: argparse._SubParsersAction) -> None:
    cv = sub.add_parser("convert", help="convert checkpoints to and from the authors' release").add_subparsers(
        dest="sub", required=True)
    cf = cv.add_parser("from-authors", help="the authors' checkpoint dir -> a flowdpt checkpoint")
    cf.add_argument("dir")
    cf.add_argument("--out", required=True, help="the flowdpt checkpoint directory to write")
    cf.set_defaults(fn=cmd_convert)
    ct = cv.add_parser("to-authors", help="a flowdpt checkpoint -> the authors' checkpoint layout")
    ct.add_argument("checkpoint")
    ct.add_argument("--out", required=True, help="the directory to write model.pth, config.json, metadata.json to")
    ct.set_defaults(fn=cmd_convert)


def cmd_convert(a: argparse.Namespace) -> int:
    from .. import interop
    done = interop.from_authors(a.dir, a.out) if a.sub == "from-authors" else interop.to_authors(a.checkpoint, a.out)
    print("\n".join(done.lines()))
    return 0
