"""Read runs' metrics.jsonl and draw their curves (returns, throughput, policy
lag, samples per insert, Q error) on one figure; needs the extra `plot` (docs/runs-and-plots.md).
"""

from __future__ import annotations

import io
import itertools
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

from common.files import UnsafeFile, read_bounded, read_text_bounded, write_atomic
from deploy.rundir.layout import CONFIG_FILE, METRICS_FILE

EXTRA_HINT = "pip install 'qfleet[plot]'"
# metrics.jsonl is read whole: about 1 KB a progress row, a row a second, so a
# week of a run; a larger one is refused in one line rather than exhausting memory.
MAX_METRICS_BYTES = 1 << 30
MAX_CONFIG_BYTES = 16 << 20
FIGSIZE_IN = (12.0, 14.0)
DPI = 100


class PlotError(ValueError):
    """A run directory that cannot be plotted: reported as one line, exit status 2."""


# ---------------------------------------------------------------- reading a run


@dataclass
class RunMetrics:
    """One run's metrics rows and what the plot needs from its config."""

    name: str
    rows: list[dict]
    batch_size: int | None = None
    target_samples_per_insert: float | None = None
    target_return: float | None = None
    target_q_error: float | None = None
    t0: float = field(init=False)

    def __post_init__(self) -> None:
        self.t0 = min((r["time"] for r in self.rows), default=0.0)

    def series(self, key: str, x: str) -> tuple[list[float], list[float]]:
        """(x, y) of every row holding `key`; x is "step" (env steps) or "wall" (s since the first row)."""
        picked = [r for r in self.rows if key in r]
        return [self._x(r, x) for r in picked], [r[key] for r in picked]

    def samples_per_insert(self) -> tuple[list[float], list[float]]:
        """(wall, ratio): learner updates x batch size / env steps, between consecutive progress rows."""
        if self.batch_size is None:
            return [], []
        ticks = [r for r in self.rows if "charts/learner_updates" in r]
        xs, ys = [], []
        for before, after in itertools.pairwise(ticks):
            steps = after["step"] - before["step"]
            if steps > 0:
                xs.append(self._x(after, "wall"))
                ys.append(
                    (after["charts/learner_updates"] - before["charts/learner_updates"]) * self.batch_size / steps
                )
        return xs, ys

    def _x(self, row: dict, x: str) -> float:
        return float(row["step"]) if x == "step" else row["time"] - self.t0


def read_metrics(path: Path) -> list[dict]:
    """metrics.jsonl's rows; a torn last line (a run still writing) is dropped, a bad line elsewhere is an error."""
    try:
        # Bounded, and only a regular file: a FIFO or /dev/zero is refused, never waited on or read forever.
        lines = read_bounded(path, MAX_METRICS_BYTES, "a run's metrics").decode("utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise PlotError(_unreadable(path, e)) from None
    rows = []
    for i, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
            if not (
                isinstance(row, dict)
                and isinstance(row.get("step"), (int, float))
                and isinstance(row.get("time"), (int, float))
            ):
                raise ValueError("not an object with a numeric step and time")
        except (ValueError, RecursionError) as e:
            if i == len(lines):
                break
            reason = "nested too deeply" if isinstance(e, RecursionError) else str(e)
            raise PlotError(f"{path}:{i}: not a metrics row ({reason})") from None
        rows.append({k: v for k, v in row.items() if isinstance(v, (int, float)) and math.isfinite(v)})
    return rows


def _unreadable(path: Path, e: OSError | UnicodeDecodeError) -> str:
    """Why metrics.jsonl at `path` cannot be read, in one line."""
    if isinstance(e, FileNotFoundError):
        return f"{path.parent}: no metrics.jsonl (not a run directory?)"
    if isinstance(e, UnicodeDecodeError):
        return f"{path}: not a text file (metrics.jsonl holds one JSON object a line)"
    if isinstance(e, UnsafeFile):  # a FIFO, a device, too large
        return f"{path}: {e}"
    return f"{path}: cannot read ({e.strerror or e})"


def read_run(run_dir: Path, name: str) -> RunMetrics:
    run = RunMetrics(name, read_metrics(Path(run_dir) / METRICS_FILE))
    try:
        config = json.loads(read_text_bounded(Path(run_dir) / CONFIG_FILE, MAX_CONFIG_BYTES, "a run's config"))
        run.batch_size = int(config["learner"]["batch_size"])
        run.target_samples_per_insert = float(config["replay"]["samples_per_insert"])
        targets = config.get("run", {})
        run.target_return = float(targets["target_return"]) if "target_return" in targets else None
        run.target_q_error = float(targets["target_q_error"]) if "target_q_error" in targets else None
    except (OSError, ValueError, KeyError, TypeError, AttributeError, RecursionError):  # UnsafeFile among them
        pass  # no usable config.json: that run's samples per insert is left out
    return run


def with_sweeps(given: list[Path]) -> tuple[list[Path], list[str]]:
    """The run directories to draw, and their labels: a sweep's directory
    (`qfleet tune`) stands for its trials' runs, each labelled by its values."""
    from deploy.rundir.sweep_dir import is_sweep, sweep_runs

    run_dirs: list[Path] = []
    names: list[str] = []
    plain = _names([d for d in given if not is_sweep(d)])
    for d in given:
        if is_sweep(d):
            for run, label in sweep_runs(d):
                run_dirs.append(run)
                names.append(label)
        else:
            run_dirs.append(d)
            names.append(plain.pop(0))
    return run_dirs, names


def _names(run_dirs: list[Path]) -> list[str]:
    """Each run's legend label: its directory's name, or its path where two names are the same."""
    names = [Path(d).resolve().name for d in run_dirs]
    return [str(d) if names.count(n) > 1 else n for d, n in zip(run_dirs, names)]


# ---------------------------------------------------------------- drawing

# (title, y label, metrics key, x): the panels, in their order on the figure.
SPI_KEY = "samples per insert"  # not a metrics key: computed from two (RunMetrics.samples_per_insert)
PANELS = (
    ("Evaluation return", "greedy mean return", "charts/eval_return", "step"),
    ("Evaluation return", "greedy mean return", "charts/eval_return", "wall"),
    ("Training return", "mean episode return", "charts/episodic_return", "step"),
    ("Training return", "mean episode return", "charts/episodic_return", "wall"),
    ("Collection throughput", "env steps / s", "charts/env_steps_per_s", "wall"),
    ("Learner throughput", "updates / s", "charts/updates_per_s", "wall"),
    ("Policy lag", "learner updates", "actors/policy_lag", "wall"),
    ("Samples per insert", "updates x batch / env steps", SPI_KEY, "wall"),
    ("Q error", "max |Q - Q*|", "charts/q_error", "wall"),  # an env with an exact model
)
X_LABELS = {"step": "env steps", "wall": "wall time since the command's start (s)"}
MAX_TARGETS_IN_LEGEND = 4  # more runs than this: the legend names the runs only
LEGEND_CHARS = 150  # about what fits across the figure in the legend's font
# Above the panels, in inches from the figure's top: the title, the legend, and the room they take.
TITLE_IN, LEGEND_IN, LEGEND_ROW_IN, TOP_MIN_IN = 0.028, 0.21, 0.154, 0.49


def _series(run: RunMetrics, key: str, x: str) -> tuple[list[float], list[float]]:
    return run.samples_per_insert() if key == SPI_KEY else run.series(key, x)


def _target(run: RunMetrics, key: str, exact: bool) -> float | None:
    """The dashed line a panel draws for `run`: its config's target for that key, if any."""
    if key == "charts/q_error":
        return run.target_q_error
    if key == "charts/eval_return" and not exact:  # with an exact model, solved is about q_error
        return run.target_return
    if key == SPI_KEY:
        return run.target_samples_per_insert or None
    return None


def plot_runs(runs: list[RunMetrics], out: Path | None = None):
    """Draw the panels some run has data for (all of them if none has) for
    `runs`; save a PNG to `out` if given (atomically, and only over a regular
    file: UnsafeFile otherwise); returns the matplotlib Figure."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    exact = any("charts/q_error" in r for run in runs for r in run.rows)
    series = {(key, x): [_series(run, key, x) for run in runs] for _, _, key, x in PANELS}
    panels = [p for p in PANELS if any(xs for xs, _ in series[p[2], p[3]])]
    if not panels:  # nothing to draw: the usual panels, each saying so
        panels = [p for p in PANELS if p[2] != "charts/q_error"]
    rows = math.ceil(len(panels) / 2)
    height = FIGSIZE_IN[1] * rows / 4
    fig = Figure(figsize=(FIGSIZE_IN[0], height), dpi=DPI)
    FigureCanvasAgg(fig)
    axes = list(fig.subplots(rows, 2, squeeze=False).ravel())
    for spare in axes[len(panels) :]:
        spare.remove()
    axes = axes[: len(panels)]
    colors = [f"C{i % 10}" for i in range(len(runs))]
    for ax, (title, ylabel, key, x) in zip(axes, panels):
        for run, color, (xs, ys) in zip(runs, colors, series[key, x]):
            _draw_run(ax, run, color, key, xs, ys, exact)
        _finish(ax, f"{title} vs {'env steps' if x == 'step' else 'wall time'}", X_LABELS[x], ylabel)
    # A sweep's trials: the dashed lines in each run's color explain themselves (no targets in the legend).
    many = len(runs) > MAX_TARGETS_IN_LEGEND
    legend_rows = _legend(fig, axes, many, height)
    names = ", ".join(run.name for run in runs)
    title = names if len(names) <= LEGEND_CHARS else f"{len(runs)} runs"
    fig.suptitle(
        f"qfleet: {title}" + ("  (dashed: each run's target, in its color)" if many else ""), y=1 - TITLE_IN / height
    )
    top_in = max(TOP_MIN_IN, LEGEND_IN + LEGEND_ROW_IN * legend_rows)
    fig.tight_layout(rect=(0, 0, 1, 1 - top_in / height))  # the panels below the legend
    if out is not None:
        # Drawn in memory, then renamed into place: savefig(path) would write
        # through a link, into a FIFO (and wait) or over a device.
        png = io.BytesIO()
        fig.savefig(png, dpi=DPI, format="png")
        write_atomic(out, png.getvalue())
    return fig


def _draw_run(ax, run: RunMetrics, color: str, key: str, xs: list, ys: list, exact: bool) -> None:
    """One run's line on one panel, and its target (dashed, in its color) where the panel has one."""
    if not xs:
        return
    marker = "." if len(xs) < 30 and key != SPI_KEY else None
    ax.plot(xs, ys, color=color, label=run.name, marker=marker)
    target = _target(run, key, exact)
    if target is not None:
        ax.axhline(target, color=color, linestyle="--", linewidth=1, label=f"{run.name}: target")


def _legend(fig, axes: list, many: bool, height: float) -> int:
    """One legend for the figure, above the panels: the same runs are on every panel (dashed: targets,
    left out when `many` runs are drawn). Returns its rows (0: no legend)."""
    legend: dict = {}
    for a in axes:
        for line in a.get_lines():
            if not (many and line.get_label().endswith(": target")):
                legend.setdefault(line.get_label(), line)
    if not legend:
        return 0
    widest = max(len(label) for label in legend)
    ncol = max(1, min(4, len(legend), LEGEND_CHARS // (widest + 4)))
    fig.legend(
        list(legend.values()),
        list(legend),
        loc="upper center",
        ncol=ncol,
        fontsize="small",
        bbox_to_anchor=(0.5, 1 - LEGEND_IN / height),
    )
    return math.ceil(len(legend) / ncol)


def _finish(ax, title: str, xlabel: str, ylabel: str) -> None:
    ax.set_title(title)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    if not ax.get_lines():
        ax.text(0.5, 0.5, "no data in metrics.jsonl", transform=ax.transAxes, ha="center", va="center", color="gray")
