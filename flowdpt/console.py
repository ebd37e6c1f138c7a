"""Plain-text tables for the terminal, shared by the CLI, the demo and the reproduction pipeline."""
from __future__ import annotations

import sys
from typing import Any, Sequence


def fmt(x: Any, nd: int = 2) -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x:.{nd}f}" if abs(x) < 1e5 else f"{x:.3g}"
    return str(x)


def print_table(rows: list[dict[str, Any]], cols: Sequence[str], file=None) -> None:
    file = file or sys.stdout
    cells = [[fmt(r.get(c)) for c in cols] for r in rows]
    w = [max(len(c), *(len(row[i]) for row in cells)) if cells else len(c) for i, c in enumerate(cols)]
    for row in [list(cols), ["-" * x for x in w], *cells]:  # header, rule, rows
        print("  ".join(v.ljust(w[i]) for i, v in enumerate(row)), file=file)
