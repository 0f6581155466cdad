"""A sweep directory's layout (`qfleet tune --out OUT`): sweep.json (the spec
`--resume` rebuilds from), trials.csv, best.toml, and each trial's qfleet run
directory in OUT/trial_ID/run."""

from __future__ import annotations

import csv
from pathlib import Path

from deploy.rundir.layout import METRICS_FILE

SWEEP_FILE = "sweep.json"
TRIALS_FILE = "trials.csv"
BEST_FILE = "best.toml"
RUN_SUBDIR = "run"  # a trial's qfleet run directory, inside Tune's trial directory


def trial_dir_name(trial_id: str) -> str:
    """A trial's directory in the sweep's: Tune's and the qfleet run's (RUN_SUBDIR) inside it."""
    return f"trial_{trial_id}"


def is_sweep(path: Path) -> bool:
    return (Path(path) / SWEEP_FILE).is_file()


def sweep_runs(out_dir: Path) -> list[tuple[Path, str]]:
    """A sweep's trial run directories that have metrics, each with a label of
    its trial and values (from trials.csv; a sweep still running: the trial's name)."""
    out_dir = Path(out_dir)
    labels: dict[str, str] = {}
    try:
        with open(out_dir / TRIALS_FILE, newline="") as f:
            for row in csv.DictReader(f):
                values = {k: v for k, v in row.items() if "." in k and v}  # the dotted config keys
                text = " ".join(
                    f"{k.split('.')[-1]}={shown(float(v)) if _is_float(v) else v}" for k, v in values.items()
                )
                labels[row.get("trial", "")] = f"{row.get('trial', '')[-5:]} {text}".strip()
    except (OSError, csv.Error, ValueError):
        pass
    found = []
    for trial in sorted(out_dir.glob("trial_*")):
        run = trial / RUN_SUBDIR
        if (run / METRICS_FILE).is_file():
            found.append((run, labels.get(trial.name, trial.name)))
    return found


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def shown(v) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)
