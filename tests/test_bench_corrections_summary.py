"""bench/corrections_summary.py: a cell folder as bench/corrections.sh and corrections_spread.sh leave it, read back.

The folder is written here with the files those scripts write (config.json, eval.json, the training log, the
round's .spent), filled with drill seed 3's recorded numbers from bench/RESULTS.md, so the summary must reproduce the
means and per-100-frame gains worked out there by hand.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "bench" / "corrections_summary.py"

# drill seed 3: successes at training seeds 3, 12, 22
ROWS = {"run0": [16, 17, 11], "run1": [19, 17, 18], "fresh": [12, 17, 12], "fresh400": [15, 15, 13]}
DEMO_FRAMES, ROUND_FRAMES, CONTROL_FRAMES = 1100, 324, 380


def write_run(cell: Path, name: str, seed: int, successes: int, human_frames: int, seconds: float) -> None:
    d = cell / name
    d.mkdir(parents=True)
    (d / "config.json").write_text(json.dumps({"train": {"seed": seed, "human_frames": human_frames}}))
    (d / "eval.json").write_text(json.dumps({"successes": successes, "episodes": 20}))
    (cell / f"{name}.log").write_text(f"...\ntrained 1500 steps (250 epochs) in {seconds} s; final loss 0.001\n")


def make_cell(root: Path, *, with_spent: bool = True) -> Path:
    cell = root / "drill-seed3"
    frames = {"run0": DEMO_FRAMES, "run1": DEMO_FRAMES + 200, "fresh": DEMO_FRAMES + CONTROL_FRAMES,
              "fresh400": DEMO_FRAMES + CONTROL_FRAMES}
    for name, scores in ROWS.items():
        for i, (seed, k) in enumerate(zip((3, 12, 22), scores)):
            write_run(cell, name if seed == 3 else f"{name}-tseed{seed}", seed, k, frames[name], 426.0 + 10 * i)
    (cell / "demos.zarr").mkdir()  # a dataset folder beside the runs is not a run
    (cell / "run1-tseed40").mkdir()  # a retraining still running: no eval.json yet
    (cell / "run1-tseed40" / "config.json").write_text(json.dumps({"train": {"seed": 40, "human_frames": 1}}))
    if with_spent:
        (cell / "corrections1.spent").write_text(f"{ROUND_FRAMES}\n")
    return cell


def summarise(*cells: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *map(str, cells)], check=False, capture_output=True,
                          text=True, timeout=60)


def test_the_summary_gives_the_rows_means_and_gains_recorded_by_hand(tmp_path):
    out = summarise(make_cell(tmp_path))
    assert out.returncode == 0, out.stderr
    text = out.stdout
    assert "| run1 | 19/20 | 17/20 | 18/20 | 18.0/20 | 324 | +1.03 |" in text
    assert "| fresh | 12/20 | 17/20 | 12/20 | 13.7/20 | 380 | −0.26 |" in text
    assert "| run0 | 16/20 | 17/20 | 11/20 | 14.7/20 | 0 | – |" in text
    assert "run1 − fresh, paired by training seed: +7, +0, +6" in text
    assert "the round's lowest ties the control's highest" in text
    assert "run1 − fresh400, paired by training seed: +4, +2, +5" in text
    assert "every round training above every control training" in text
    assert "training: 12 runs, 426–446 s each" in text
    assert "| drill-seed3 | 16, 17, 11 (14.7) | 19, 17, 18 (18.0; 324) | 12, 17, 12 (13.7; 380) | 15, 15, 13 (14.3) |" \
        " +1.03 / −0.26 |" in text


def test_a_seed_one_row_lacks_is_shown_as_not_run(tmp_path):
    cell = make_cell(tmp_path)
    for f in (cell / "run1-tseed22").iterdir():
        f.unlink()
    (cell / "run1-tseed22").rmdir()
    out = summarise(cell)
    assert out.returncode == 0, out.stderr
    assert "| run1 | 19/20 | 17/20 | not run | 18.0/20 | 324 |" in out.stdout
    assert "run1 − fresh, paired by training seed: +7, +0;" in out.stdout


def test_a_missing_stage_is_one_clear_error(tmp_path):
    out = summarise(make_cell(tmp_path, with_spent=False))
    assert out.returncode == 2 and "corrections1.spent: missing" in out.stderr and not out.stdout
    out = summarise(tmp_path / "nowhere")
    assert out.returncode == 2 and "not a folder" in out.stderr
