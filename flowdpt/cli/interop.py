"""``convert from-authors`` and ``convert to-authors``: checkpoints to and from the authors' release."""
from __future__ import annotations

import argparse


def add(sub: argparse._SubParsersAction) -> None:
    cv = sub.add_parser("convert", help="convert checkpoints to and from the authors' release").add_subparsers(
        dest="sub", required=True)
    cf = cv.add_parser("from-authors", help="the authors' checkpoint dir (model.pth, config.json, metadata.json) "
                                            "-> a flowdpt checkpoint")
    cf.add_argument("dir")
    cf.add_argument("--out", required=True, help="the flowdpt checkpoint directory to write")
    cf.set_defaults(fn=cmd_convert_from)
    ct = cv.add_parser("to-authors", help="a flowdpt checkpoint -> the authors' checkpoint layout")
    ct.add_argument("checkpoint")
    ct.add_argument("--out", required=True, help="the directory to write model.pth, config.json, metadata.json to")
    ct.set_defaults(fn=cmd_convert_to)


def cmd_convert_from(a: argparse.Namespace) -> int:
    from ..interop import from_authors
    print("\n".join(from_authors(a.dir, a.out).lines()))
    return 0


def cmd_convert_to(a: argparse.Namespace) -> int:
    from ..interop import to_authors
    print("\n".join(to_authors(a.checkpoint, a.out).lines()))
    return 0
