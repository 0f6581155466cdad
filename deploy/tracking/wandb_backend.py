"""run.tracking = "wandb": a run in Weights & Biases, its files in the run directory.

W&B's own settings choose online or offline (WANDB_MODE, WANDB_API_KEY);
with no key here it runs offline (`wandb sync RUN_DIR/wandb/offline-run-*`
sends it later). Its files go under RUN_DIR/wandb/ (never the working
directory), written without symlinks: a run directory holds none
(deploy/rundir/layout.py refuses them on resume). Params are the config
(flattened), each metrics.jsonl row one W&B step with `env_steps` as its
x-axis, the summary the run's summary, the best policy and plot saved as
files.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any


class WandbBackend:
    def __init__(self, project: str, run_dir: Path):
        import wandb

        self.wandb = wandb
        self.project, self.dir = project, Path(run_dir)
        mode = os.environ.get("WANDB_MODE") or ("online" if os.environ.get("WANDB_API_KEY") else "offline")
        self.mode = mode
        self.run: Any = None

    def start(self, name: str, params: dict[str, Any], tags: dict[str, str]) -> None:
        settings = self.wandb.Settings(symlink=False, console="off", silent=True, x_disable_stats=True)
        self.run = self.wandb.init(
            project=self.project,
            name=name,
            dir=str(self.dir),
            mode=self.mode,  # type: ignore[arg-type]  # W&B's own names, from its own WANDB_MODE
            config=params,
            tags=[f"{k}={v}"[:64] for k, v in tags.items() if k == "qfleet.sweep"],
            notes=tags.get("qfleet.run_dir"),
            settings=settings,
            reinit="create_new",
        )
        self.run.define_metric("*", step_metric="env_steps")

    def log(self, rows: list[dict[str, float]]) -> None:
        for row in rows:
            self.run.log({"env_steps": row["step"], **{k: v for k, v in row.items() if k not in ("step", "time")}})

    def finish(self, summary: dict[str, Any], files: list[Path]) -> None:
        for key, value in summary.items():
            if isinstance(value, (int, float, str, bool)) or value is None:
                self.run.summary[f"qfleet/{key}"] = value
        for path in files:  # copied, not run.save()d: that hard-links them, and a run directory's files have one name
            if path.is_file():
                copy = Path(self.run.dir) / path.name
                shutil.copyfile(path, copy)
                self.run.save(str(copy), base_path=self.run.dir, policy="now")  # already in place: named, not linked
        self.run.finish(exit_code=0 if summary.get("status") == "finished" else 1)
        _links_to_copies(self.dir / "wandb")


def _links_to_copies(folder: Path) -> None:
    """W&B links its service's log into a run's logs/ (symlink=False or not): a
    run directory holds no links, so each becomes a copy of what it names."""
    for path in folder.rglob("*"):
        if path.is_symlink():
            target = path.resolve()
            path.unlink()
            if target.is_file():
                shutil.copyfile(target, path)
