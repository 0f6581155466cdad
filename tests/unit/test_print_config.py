"""`qfleet train --print-config`: the config a run would take (its include merged, --set applied), whole, as
TOML that reads back to the same Config; nothing is started or claimed."""

import tomllib
from pathlib import Path

from common.config import from_dict, load
from deploy.cli.main import main

REPO = Path(__file__).resolve().parents[2]
BREAKOUT = REPO / "deploy" / "configs" / "minatar-breakout.toml"
BASE = REPO / "deploy" / "configs" / "parts" / "minatar.toml"


def test_the_merged_config_is_printed_whole_and_reads_back_to_the_runs_config(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # a run would claim runs/ here
    assert main(["train", str(BREAKOUT), "--set", "learner.lr=0.0007", "--print-config"]) == 0
    printed = tomllib.loads(capsys.readouterr().out)
    assert from_dict(printed) == load(BREAKOUT, ["learner.lr=0.0007"])
    assert printed["env"]["id"] == "MinAtar/Breakout-v1"  # the game's own file
    assert printed["learner"]["lr"] == 0.0007  # the override
    base = tomllib.loads(BASE.read_text())
    assert printed["actors"]["envs_per_collector"] == base["actors"]["envs_per_collector"]  # from the include
    assert "include" not in printed  # merged, not named
    assert list(tmp_path.iterdir()) == []  # no run directory claimed


def test_a_bad_override_is_refused_in_one_line_naming_the_key(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["train", str(BREAKOUT), "--set", "learner.lrr=1", "--print-config"]) == 2
    out, err = capsys.readouterr()
    assert out == "" and "learner.lrr" in err and len(err.strip().splitlines()) == 1
    assert list(tmp_path.iterdir()) == []
