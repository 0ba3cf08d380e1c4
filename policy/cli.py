"""Console entry points ``dp3-train`` and ``dp3-eval``; they say so until the trainer lands (issue #6)."""

from __future__ import annotations

import sys


def _not_yet(name: str) -> int:
    print(f"{name}: not implemented yet - the DP3 trainer and evaluation land with issue #6.", file=sys.stderr)
    return 2


def train_main(argv: list[str] | None = None) -> int:
    return _not_yet("dp3-train")


def eval_main(argv: list[str] | None = None) -> int:
    return _not_yet("dp3-eval")
