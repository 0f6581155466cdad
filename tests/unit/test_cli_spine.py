"""The qfleet command itself: bare `qfleet` shows the help, --version, what train and resume say about themselves,
and the first line a Ray job prints before Ray's seconds of start-up."""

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
