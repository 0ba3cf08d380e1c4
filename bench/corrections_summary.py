"""Summarise corrections cells: the rows, their means over training seeds and the gain per 100 human frames.

Run: python bench/corrections_summary.py CELL_DIR [CELL_DIR ...]

A cell is one task-seed folder that `bench/corrections.sh` wrote and `bench/corrections_spread.sh` may have retrained
(``run0`` the baseline, ``run1``… the rounds, ``fresh`` / ``fresh<offset>`` the controls, ``<run>-tseed<s>`` the same
run at another training seed). Everything is read from what those scripts left: each run's ``config.json`` (datasets,
training seed), ``eval.json`` (successes) and ``<run>.log`` (training time), and the rounds' ``corrections<r>.spent``
(the operator's frames, counted before failed corrections were left out). A control's human frames are its fresh
demos' frames: its training frames less the baseline's (both train on every frame).

Per cell it prints one line per row (successes by training seed, the mean, human frames beyond the 10 demos, and
rollouts gained per 100 human frames over the baseline's mean), the comparisons between the last round and each
control (paired by training seed; whether every round training beats every control training), and the range of
training times. The last table is the cross-cell one in bench/RESULTS.md. Rows trained at different training seeds
are compared only on the seeds they share; a seed missing from one row is printed as ``not run``.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

TRAINED = re.compile(r"trained \d+ steps \(\d+ epochs\) in (\d+(?:\.\d+)?) s")


class CellError(ValueError):
    """A cell folder lacks what bench/corrections.sh writes."""


@dataclass
class Row:
    """One run of a cell and its retrainings: successes of 20 by training seed."""

    name: str
    kind: str  # "baseline", "round", "control"
    successes: dict[int, int] = field(default_factory=dict)
    episodes: int = 20
    human_frames: int = 0
    train_seconds: list[float] = field(default_factory=list)

    @property
    def mean(self) -> float:
        return sum(self.successes.values()) / len(self.successes)

    def gain_per_100(self, baseline: Row) -> float | None:
        """Rollouts of ``episodes`` gained over the baseline's mean per 100 human frames."""
        if not self.human_frames:
            return None
        return 100.0 * (self.mean - baseline.mean) / self.human_frames


def _json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise CellError(f"{path}: missing (run bench/corrections.sh, then bench/corrections_spread.sh)") from None


def _train_seconds(log: Path) -> float | None:
    if not log.exists():
        return None
    m = TRAINED.search(log.read_text(errors="replace"))
    return float(m.group(1)) if m else None


def _kind(name: str) -> str | None:
    """What a run folder bench/corrections.sh names ``name`` is, or None for another folder (e.g. a dataset's)."""
    if name == "run0":
        return "baseline"
    if re.fullmatch(r"run\d+", name):
        return "round"
    if re.fullmatch(r"fresh\d*", name):
        return "control"
    return None


def load_cell(cell: Path) -> list[Row]:
    """The cell's rows, baseline first, then rounds, then controls (``fresh`` before ``fresh<offset>``)."""
    if not cell.is_dir():
        raise CellError(f"{cell}: not a folder (give the task-seed folder bench/corrections.sh wrote, e.g. OUT/lift-seed4)")
    rows: dict[str, Row] = {}
    for cfg_path in sorted(cell.glob("*/config.json")):
        run_dir = cfg_path.parent
        if not (run_dir / "eval.json").exists():
            continue  # a training still running or one that stopped
        base = run_dir.name.split("-tseed")[0]
        kind = _kind(base)
        if kind is None:
            continue
        ev = _json(run_dir / "eval.json")
        seed = int(_json(cfg_path)["train"]["seed"])
        row = rows.setdefault(base, Row(base, kind, episodes=int(ev["episodes"])))
        if seed in row.successes:
            raise CellError(f"{run_dir}: training seed {seed} appears twice in {base}")
        row.successes[seed] = int(ev["successes"])
        secs = _train_seconds(cell / f"{run_dir.name}.log")
        if secs is not None:
            row.train_seconds.append(secs)
    if "run0" not in rows:
        raise CellError(f"{cell}: no run0 with config.json and eval.json (the baseline; run bench/corrections.sh)")
    base_frames = _json(cell / "run0" / "config.json")["train"]["human_frames"]
    spent = 0
    for r in sorted((n for n in rows if rows[n].kind == "round"), key=lambda n: int(n[3:])):
        f = cell / f"corrections{r[3:]}.spent"
        if not f.exists():
            raise CellError(f"{f}: missing (bench/corrections.sh writes it when it records round {r[3:]})")
        spent += int(f.read_text().split()[0])
        rows[r].human_frames = spent  # the operator's frames of every round up to this one
    for name, row in rows.items():
        if row.kind == "control":
            row.human_frames = int(_json(cell / name / "config.json")["train"]["human_frames"]) - int(base_frames)
    order = {"baseline": 0, "round": 1, "control": 2}
    return sorted(rows.values(), key=lambda r: (order[r.kind], len(r.name), r.name))


def _scores(row: Row, seeds: list[int], of: str = "") -> list[str]:
    """The row's successes at each of ``seeds`` (``of`` appended, e.g. "/20"), "not run" where it has none."""
    return [f"{row.successes[s]}{of}" if s in row.successes else "not run" for s in seeds]


class TableRow(NamedTuple):
    """One cell's line of the cross-cell table."""

    cell: str
    baseline: str
    round: str
    controls: list[str]
    gains: str


def _gain(g: float | None) -> str:
    return "–" if g is None else f"{g:+.2f}".replace("-", "−")


def describe(cell: Path) -> tuple[list[str], TableRow]:
    """Lines for one cell, and its line of the cross-cell table."""
    rows = load_cell(cell)
    baseline = rows[0]
    seeds = sorted({s for r in rows for s in r.successes})
    lines = [f"## {cell.name} (training seeds {', '.join(map(str, seeds))})", ""]
    lines += ["| run | " + " | ".join(f"seed {s}" for s in seeds) + " | mean | human frames | per 100 human frames |"]
    lines += ["|---|" + "---|" * (len(seeds) + 3)]
    for r in rows:
        cells = _scores(r, seeds, of=f"/{r.episodes}")
        lines.append(f"| {r.name} | " + " | ".join(cells) + f" | {r.mean:.1f}/{r.episodes} | {r.human_frames} | "
                     f"{_gain(r.gain_per_100(baseline))} |")
    rounds = [r for r in rows if r.kind == "round"]
    controls = [r for r in rows if r.kind == "control"]
    lines.append("")
    if rounds and controls:
        last = rounds[-1]
        for c in controls:
            shared = [s for s in seeds if s in last.successes and s in c.successes]
            paired = ", ".join(f"{last.successes[s] - c.successes[s]:+d}" for s in shared)
            above = min(last.successes.values()) > max(c.successes.values())
            tie = min(last.successes.values()) == max(c.successes.values())
            verdict = ("every round training above every control training" if above else
                       "the round's lowest ties the control's highest" if tie else "the two overlap")
            lines.append(f"{last.name} − {c.name}, paired by training seed: {paired}; means {last.mean:.1f} − "
                         f"{c.mean:.1f} = {last.mean - c.mean:+.1f}; {verdict}")
    secs = [s for r in rows for s in r.train_seconds]
    if secs:
        lines.append(f"training: {len(secs)} runs, {min(secs):.0f}–{max(secs):.0f} s each")
    lines.append("")

    def cellfmt(r: Row, frames: bool) -> str:
        extra = f"; {r.human_frames}" if frames else ""
        return f"{', '.join(_scores(r, seeds))} ({r.mean:.1f}{extra})"

    g_round = rounds[-1].gain_per_100(baseline) if rounds else None
    g_ctrl = controls[0].gain_per_100(baseline) if controls else None
    return lines, TableRow(cell.name, cellfmt(baseline, False), cellfmt(rounds[-1], True) if rounds else "–",
                           [cellfmt(c, i == 0) for i, c in enumerate(controls)], f"{_gain(g_round)} / {_gain(g_ctrl)}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("cells", nargs="+", type=Path, help="task-seed folders bench/corrections.sh wrote")
    a = p.parse_args(argv)
    table: list[TableRow] = []
    try:
        for cell in a.cells:
            lines, row = describe(cell)
            print("\n".join(lines))
            table.append(row)
    except CellError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    n_controls = max(len(t.controls) for t in table)
    controls = ["the control, first scene set (human frames)", *[f"control {i + 1}" for i in range(1, n_controls)]]
    controls = controls[:n_controls]  # no control column where no cell has a control
    head = ["cell", "baseline", "the round (human frames)", *controls,
            "per 100 human frames over the baseline mean: round / first control"]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for t in table:  # a cell with fewer controls is padded so the gains stay in the last column
        cols = [t.cell, t.baseline, t.round, *t.controls, *["–"] * (n_controls - len(t.controls)), t.gains]
        print("| " + " | ".join(cols) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
