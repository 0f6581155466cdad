"""`qfleet plot`: the PNG is written, and every line drawn is exactly metrics.jsonl's values."""

from __future__ import annotations

import itertools
import json
import sys
from pathlib import Path

import matplotlib.image
import pytest
from cli_runner import run_command

from deploy.cli.plot import add_plot_parser
from deploy.rundir.layout import CONFIG_FILE
from deploy.tools.plot import DPI, FIGSIZE_IN, plot_runs, read_run

BATCH = 64
T0 = 1_700_000_000.0

# The panels a run with every column draws, in order.
USUAL_TITLES = [
    "Evaluation return vs env steps",
    "Evaluation return vs wall time",
    "Training return vs env steps",
    "Training return vs wall time",
    "Collection throughput vs wall time",
    "Learner throughput vs wall time",
    "Policy lag vs wall time",
    "Samples per insert vs wall time",
]


def write_run(path: Path, scale: float, with_config: bool = True) -> list[dict]:
    """A run as the monitor writes it: progress rows every second, evaluation rows between them."""
    rows = []
    updates = 0
    for i in range(1, 9):
        steps = 1000 * i
        updates += int(40 * i * scale)  # a varying rate, so samples per insert changes row to row
        rows.append(
            {
                "step": steps,
                "time": T0 + i,
                "charts/env_steps_per_s": 1000.0 * scale,
                "charts/updates_per_s": 40.0 * i * scale,
                "charts/learner_updates": updates,
                "replay/size": steps,
                "actors/policy_lag": 20.0 + i,
                **({"charts/episodic_return": 10.0 * i * scale} if i > 1 else {}),  # no episode finished at first
            }
        )
        if i % 2 == 0:
            rows.append(
                {
                    "step": steps,
                    "time": T0 + i + 0.5,
                    "charts/eval_return": 50.0 * i * scale,
                    "charts/eval_min_return": 1.0,
                }
            )
    path.mkdir(parents=True)
    (path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    if with_config:
        (path / CONFIG_FILE).write_text(
            json.dumps({"learner": {"batch_size": BATCH}, "replay": {"samples_per_insert": 2.0}})
        )
    return rows


def lines_by_label(ax) -> dict:
    return {line.get_label(): (list(line.get_xdata()), list(line.get_ydata())) for line in ax.get_lines()}


def test_the_png_and_every_series(tmp_path):
    rows_a = write_run(tmp_path / "a", 1.0)
    rows_b = write_run(tmp_path / "b", 0.5)
    out = tmp_path / "plot.png"
    fig = plot_runs([read_run(tmp_path / "a", "a"), read_run(tmp_path / "b", "b")], out)

    image = matplotlib.image.imread(out)
    assert image.shape[:2] == (round(FIGSIZE_IN[1] * DPI), round(FIGSIZE_IN[0] * DPI))
    assert image.std() > 0.05  # not a blank page
    assert len(fig.axes) == 8
    titles = [ax.get_title() for ax in fig.axes]
    assert titles == USUAL_TITLES
    for ax in fig.axes:
        assert ax.get_xlabel() and ax.get_ylabel()
        assert ax.get_legend() is None  # the runs are named once, above the panels
    (legend,) = fig.legends
    assert [t.get_text() for t in legend.get_texts()] == ["a", "b", "a: target", "b: target"]

    for name, rows in (("a", rows_a), ("b", rows_b)):

        def expect(key, x, rows=rows):
            picked = [r for r in rows if key in r]
            return [r["step"] if x == "step" else r["time"] - T0 - 1 for r in picked], [r[key] for r in picked]

        panels = [lines_by_label(ax)[name] for ax in fig.axes]
        assert panels[0] == expect("charts/eval_return", "step")
        assert panels[1] == expect("charts/eval_return", "wall")
        assert panels[2] == expect("charts/episodic_return", "step")
        assert panels[3] == expect("charts/episodic_return", "wall")
        assert panels[4] == expect("charts/env_steps_per_s", "wall")
        assert panels[5] == expect("charts/updates_per_s", "wall")
        assert panels[6] == expect("actors/policy_lag", "wall")
        # Samples per insert: updates x batch over env steps between consecutive progress rows.
        ticks = [r for r in rows if "charts/learner_updates" in r]
        ratio = [
            (b["charts/learner_updates"] - a["charts/learner_updates"]) * BATCH / (b["step"] - a["step"])
            for a, b in itertools.pairwise(ticks)
        ]
        xs, ys = panels[7]
        assert xs == [t["time"] - T0 - 1 for t in ticks[1:]]
        assert ys == pytest.approx(ratio) and len(set(ys)) > 1
        target = lines_by_label(fig.axes[7])[f"{name}: target"]
        assert set(target[1]) == {2.0}
    assert panels[0][1][0] == 50.0  # b's own first evaluation (50 * 2 * 0.5), not a's (100)


def run_cli(capsys, *argv):
    return run_command(capsys, add_plot_parser, "plot", *argv)


def test_command_writes_into_the_run_by_default(tmp_path, capsys):
    write_run(tmp_path / "run", 1.0, with_config=False)
    code, out, err = run_cli(capsys, str(tmp_path / "run"))
    assert code == 0 and out.strip() == str(tmp_path / "run" / "plot.png")
    assert (tmp_path / "run" / "plot.png").stat().st_size > 10_000
    assert "samples per insert is left out" in err  # no config.json: no batch size


def test_a_torn_last_line_is_dropped_but_a_bad_line_is_an_error(tmp_path, capsys):
    rows = write_run(tmp_path / "run", 1.0)
    metrics = tmp_path / "run" / "metrics.jsonl"
    with metrics.open("a") as f:
        f.write('{"step": 9000, "ti')  # a run still writing
    assert len(read_run(tmp_path / "run", "run").rows) == len(rows)
    metrics.write_text("{}\n" + metrics.read_text())
    code, out, err = run_cli(capsys, str(tmp_path / "run"), "--out", str(tmp_path / "x.png"))
    assert code == 2 and out == "" and err.startswith(f"qfleet plot: {metrics}:1: not a metrics row")


def test_bad_input_exits_2_with_one_line(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    code, _, err = run_cli(capsys, str(tmp_path / "empty"))
    assert code == 2 and err == f"qfleet plot: {tmp_path / 'empty'}: no metrics.jsonl (not a run directory?)\n"
    write_run(tmp_path / "run", 1.0)
    code, _, err = run_cli(capsys, str(tmp_path / "run"), "--out", str(tmp_path / "plot.pdf"))
    assert code == 2 and "must be a .png file" in err and len(err.splitlines()) == 1


def test_without_matplotlib_the_command_names_the_extra(tmp_path, capsys, monkeypatch):
    write_run(tmp_path / "run", 1.0)
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib now raises ImportError
    code, out, err = run_cli(capsys, str(tmp_path / "run"))
    assert code == 2 and out == ""
    assert err == "qfleet plot: matplotlib is not installed; pip install 'qfleet[plot]'\n"
    assert not (tmp_path / "run" / "plot.png").exists()


def test_wall_time_counts_from_the_commands_start_and_targets_are_drawn(tmp_path):
    """The monitor's first row is the command's start (Ray's start-up included); the eval panels draw
    run.target_return, and an env with an exact model gets a q_error panel with run.target_q_error."""
    rows = write_run(tmp_path / "a", 1.0)
    start = {"step": 0, "time": T0 - 3.0}  # 4 s before the first progress row
    q_rows = [
        {"step": r["step"], "time": r["time"], "charts/q_error": 1.0 / r["step"]}
        for r in rows
        if "charts/eval_return" in r
    ]
    text = (tmp_path / "a" / "metrics.jsonl").read_text()
    (tmp_path / "a" / "metrics.jsonl").write_text(
        json.dumps(start) + "\n" + text + "".join(json.dumps(r) + "\n" for r in q_rows)
    )
    config = json.loads((tmp_path / "a" / CONFIG_FILE).read_text())
    config["run"] = {"target_return": 475.0, "target_q_error": 0.05}
    (tmp_path / "a" / CONFIG_FILE).write_text(json.dumps(config))
    fig = plot_runs([read_run(tmp_path / "a", "a")], tmp_path / "plot.png")
    titles = [ax.get_title() for ax in fig.axes if ax.get_visible()]
    assert titles[-1] == "Q error vs wall time" and len(titles) == 9
    xs, _ = lines_by_label(fig.axes[1])["a"]  # evaluation return vs wall time
    assert xs[0] == pytest.approx(rows[2]["time"] - (T0 - 3.0))
    q_panel = lines_by_label(fig.axes[titles.index("Q error vs wall time")])
    assert q_panel["a: target"][1] == [0.05, 0.05]
    assert q_panel["a"][1] == [r["charts/q_error"] for r in q_rows]
    # With an exact model, solved is about q_error: no return target on the eval panels.
    assert "a: target" not in lines_by_label(fig.axes[0])


def test_the_eval_panels_draw_the_return_target(tmp_path):
    write_run(tmp_path / "a", 1.0)
    config = json.loads((tmp_path / "a" / CONFIG_FILE).read_text())
    (tmp_path / "a" / CONFIG_FILE).write_text(json.dumps({**config, "run": {"target_return": 475.0}}))
    fig = plot_runs([read_run(tmp_path / "a", "a")])
    assert lines_by_label(fig.axes[0])["a: target"][1] == [475.0, 475.0]
    assert lines_by_label(fig.axes[1])["a: target"][1] == [475.0, 475.0]


def test_a_panel_no_run_has_data_for_is_left_out(tmp_path):
    """No q_error column (no exact model), no policy lag and no config.json (no samples per insert): those
    panels are not drawn, the others close up, and no panel is left saying it has no data."""
    write_run(tmp_path / "a", 1.0, with_config=False)
    metrics = tmp_path / "a" / "metrics.jsonl"
    rows = [json.loads(line) for line in metrics.read_text().splitlines()]
    metrics.write_text(
        "".join(json.dumps({k: v for k, v in r.items() if k != "actors/policy_lag"}) + "\n" for r in rows)
    )
    out = tmp_path / "plot.png"
    fig = plot_runs([read_run(tmp_path / "a", "a")], out)
    titles = [ax.get_title() for ax in fig.axes]
    assert titles == USUAL_TITLES[:6]  # no policy lag, no samples per insert (no config)
    assert all(ax.get_lines() and not ax.texts for ax in fig.axes)  # every panel drawn holds a line
    assert matplotlib.image.imread(out).shape[0] == round(FIGSIZE_IN[1] * 3 / 4 * DPI)  # three rows, not four

    # Panels some run has data for are drawn: a second run with a config brings samples per insert back,
    # an odd count leaves no empty axes beside the last panel.
    write_run(tmp_path / "b", 1.0)
    fig = plot_runs([read_run(tmp_path / "a", "a"), read_run(tmp_path / "b", "b")])
    titles = [ax.get_title() for ax in fig.axes]
    assert titles[-2:] == ["Policy lag vs wall time", "Samples per insert vs wall time"] and len(titles) == 8
    assert "Q error vs wall time" not in titles
    assert set(lines_by_label(fig.axes[-1])) == {"b", "b: target"}


def test_a_run_with_no_data_at_all_still_draws_the_usual_panels(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "metrics.jsonl").write_text(json.dumps({"step": 0, "time": T0}) + "\n")
    fig = plot_runs([read_run(tmp_path / "a", "a")])
    assert len(fig.axes) == 8 and all(t.get_text() == "no data in metrics.jsonl" for ax in fig.axes for t in ax.texts)


def test_a_missing_path_a_file_or_a_folder_of_runs_is_one_line_naming_it(tmp_path, capsys):
    code, _, err = run_cli(capsys, str(tmp_path / "nope"))
    assert code == 2 and err == f"qfleet plot: {tmp_path / 'nope'}: no such directory\n"
    (tmp_path / "notes.txt").write_text("hello")
    code, _, err = run_cli(capsys, str(tmp_path / "notes.txt"))
    assert code == 2 and err.count("\n") == 1 and f"{tmp_path / 'notes.txt'}: a file, not a run directory" in err
    write_run(tmp_path / "runs" / "a", 1.0)
    write_run(tmp_path / "runs" / "b", 2.0)
    code, _, err = run_cli(capsys, str(tmp_path / "runs"))
    assert code == 2 and err == (
        f"qfleet plot: {tmp_path / 'runs'}: a folder of 2 runs, not a run; give them: "
        f"{tmp_path / 'runs' / 'a'}, {tmp_path / 'runs' / 'b'}\n"
    )
    assert not (tmp_path / "runs" / "plot.png").exists()
