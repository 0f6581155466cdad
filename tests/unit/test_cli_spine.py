"""The qfleet command itself: bare `qfleet` shows the help, --version, what train and resume say about themselves,
and the first line a Ray job prints before Ray's seconds of start-up."""

from pathlib import Path

import pytest

from deploy.cli import main as cli


def test_bare_qfleet_prints_the_help_and_exits_0(capsys):
    assert cli.main([]) == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: qfleet") and "train" in out and "eval" in out


def test_version(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["--version"])
    assert e.value.code == 0
    from importlib.metadata import version

    assert capsys.readouterr().out.strip() == f"qfleet {version('qfleet')}"


@pytest.mark.parametrize("command, words", [("train", "Train a Q-network"), ("resume", "Continue an interrupted")])
def test_train_and_resume_describe_themselves(capsys, command, words):
    with pytest.raises(SystemExit):
        cli.main([command, "--help"])
    out = " ".join(capsys.readouterr().out.split())  # argparse wraps the help where its widest option says
    assert words in out
    if command == "train":  # the config's default and the shipped configs
        assert "default: deploy/configs/cartpole.toml" in out and "minatar-" in out


def test_a_ray_job_says_what_it_starts_before_ray_does(tmp_path, capsys, monkeypatch):
    import deploy.job.ray.launch

    seen = {}

    def fake_run_ray(config, run_dir, start_time, **kwargs):
        seen["stderr"] = capsys.readouterr().err  # what the user saw before Ray started

    monkeypatch.setattr(deploy.job.ray.launch, "run_ray", fake_run_ray)
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    assert cli.main(["train", "--out", str(tmp_path / "run")]) == 0
    assert seen["stderr"].splitlines() == [
        f"CartPole-v1: starting an embedded Ray (a few seconds) ...; run directory {tmp_path / 'run'}"
    ]


@pytest.mark.parametrize("setting, to_terminal", [(None, False), ("1", True), ("0", False)])
def test_ray_workers_output_stays_off_the_terminal_unless_asked_for(monkeypatch, setting, to_terminal):
    """Their logs stay on disk in Ray's session directory; QFLEET_WORKER_LOGS=1 brings them to the terminal."""
    import deploy.job.ray.ray_session as launch

    if setting is None:
        monkeypatch.delenv("QFLEET_WORKER_LOGS", raising=False)
    else:
        monkeypatch.setenv("QFLEET_WORKER_LOGS", setting)
    calls = []
    monkeypatch.setattr(launch.ray, "init", lambda **kwargs: calls.append(kwargs))
    monkeypatch.setattr(launch, "check_reachable", lambda address, timeout_s=None: None)
    launch._init_embedded()
    # ray_session goes on past init; only the call's arguments matter here
    with pytest.raises(RuntimeError, match="stop here"):
        with launch.ray_session("127.0.0.1:6379"):
            raise RuntimeError("stop here")
    assert [c["log_to_driver"] for c in calls] == [to_terminal, to_terminal]


# -- the runs a command reads (spine.reads_runs, deploy/cli/store.py) ---------


def _toy_command(seen: dict):
    """A command of this test's own, declaring its RUN_DIRs as runs (plot's files), its
    --out left out going into its one run: what the spine does for any such command."""
    import argparse

    from deploy.cli.spine import declare, reads_runs
    from deploy.cli.store import RunArgument
    from deploy.rundir.storage import PLOT_FILES

    def toy_main(args) -> int:
        seen["runs"] = list(args.runs)
        seen["files"] = [sorted(p.name for p in Path(r).iterdir()) for r in args.runs]
        Path(args.out).write_text("drawn")
        return args.status

    parser = argparse.ArgumentParser(prog="toy")
    p = declare(parser.add_subparsers(dest="command"), "toy", toy_main, "a toy", "Reads runs.", "examples:\n")
    p.add_argument("runs", nargs="+")
    p.add_argument("--out", default=None)
    p.add_argument("--status", type=int, default=0)
    reads_runs(p, RunArgument("runs", files=PLOT_FILES, into_run=lambda args: "toy.txt"))
    return parser


def _a_run_in(uri: str) -> None:
    from common import storage

    for name in ("config.json", "summary.json", "metrics.jsonl", "best-policy.msgpack"):
        storage.write_bytes(storage.join(uri, name), b"{}")


def test_a_run_in_a_store_is_read_through_a_local_copy_and_what_goes_into_it_is_uploaded(bucket, capsys):
    from common import storage
    from deploy.cli.spine import run

    uri = storage.join(bucket, "one")
    _a_run_in(uri)
    seen: dict = {}
    assert run(_toy_command(seen).parse_args(["toy", uri])) == 0
    (copy,) = seen["runs"]
    assert copy != uri and seen["files"] == [["config.json", "metrics.jsonl", "summary.json"]]  # plot's files only
    assert not Path(copy).exists()  # the copy lives as long as the command
    assert storage.read_bounded(storage.join(uri, "toy.txt"), 100) == b"drawn"
    assert capsys.readouterr().err == f"toy.txt: uploaded to {uri}/toy.txt\n"

    storage.remove(storage.join(uri, "toy.txt"))
    assert run(_toy_command(seen).parse_args(["toy", uri, "--status", "1"])) == 1
    assert "toy.txt" not in storage.listdir(uri)  # a failed command's file stays out of the run


def test_local_runs_reach_the_command_as_given_and_a_store_out_is_refused(bucket, tmp_path, capsys):
    from common import storage
    from deploy.cli.spine import run

    uri = storage.join(bucket, "two")
    _a_run_in(uri)
    (tmp_path / "local").mkdir()
    given = f"{tmp_path}/local/"  # the trailing slash kept: the command says paths as the user typed them
    seen: dict = {}
    out = str(tmp_path / "both.txt")
    assert run(_toy_command(seen).parse_args(["toy", given, uri, "--out", out])) == 0
    local_files, copied_files = seen["files"]
    assert (
        seen["runs"][0] == given
        and local_files == []
        and copied_files == ["config.json", "metrics.jsonl", "summary.json"]
    )
    assert Path(out).read_text() == "drawn" and "toy.txt" not in storage.listdir(uri)  # two runs: --out was given
    assert capsys.readouterr().err == ""

    assert run(_toy_command(seen).parse_args(["toy", uri, "--out", f"{bucket}/x.png"])) == 2
    assert capsys.readouterr().err == (
        f"qfleet: --out {bucket}/x.png: write to a local file (a run's own x.png goes into the run: leave --out out)\n"
    )
