"""Console entry point ``dp3-view``; it says so until the viewer lands (issue #7)."""

from __future__ import annotations

import sys


def main(argv: list[str] | None = None) -> int:
    print("dp3-view: not implemented yet - the dataset viewer lands with issue #7.", file=sys.stderr)
    return 2
