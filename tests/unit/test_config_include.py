"""Config files that share a base (`include = "base.toml"`), and to_toml: a merged config written out whole."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.config import Config, ConfigError, from_dict, load, read_document, to_toml

CONFIGS = Path(__file__).resolve().parents[2] / "deploy" / "configs"

# The five MinAtar configs as they were before they shared deploy/configs/parts/minatar.toml
# (461fa8f: each file whole), frozen here: the split must load to exactly these.
_MINATAR_BEFORE = {
    "actors": {
        "num_collectors": 1,
        "envs_per_collector": 32,
        "n_step": 3,
        "gamma": 0.99,
        "epsilon_schedule": "linear",
        "linear_start": 1.0,
        "linear_end": 0.01,
        "linear_decay_steps": 250_000,
        "chunk_size": 1024,
    },
    "replay": {
        "num_shards": 1,
        "capacity": 500_000,
        "min_size": 10_000,
        "prioritized": True,
        "samples_per_insert": 8.0,
        "rate_tolerance": 16_384,
    },
    "learner": {
        "network": "small_cnn",
        "hidden": [128],
        "lr": 5e-4,
        "batch_size": 128,
        "target_period": 500,
        "publish_period": 50,
        "huber_delta": 1.0,
        "parallel_bootstrap": True,  # since 2026-12-25 (the base's, so every game's)
    },
}
_RUN_BEFORE = {
    "eval_epsilon": 0.1,
    "stop_on_target": False,
    "confirm_best": True,  # since 2026-12-25
    "max_wall_s": 1200.0,
    "max_env_steps": 50_000_000,
    "eval_episodes": 20,
    "eval_period_s": 10.0,
    "checkpoint_period_s": 30.0,
    "snapshot_period_s": 120.0,
}
_GAMES_BEFORE = {
    "asterix": ({"id": "MinAtar/Asterix-v1"}, {"target_return": 17.0}),
    "breakout": ({"id": "MinAtar/Breakout-v1"}, {"target_return": 10.0}),
    "freeway": ({"id": "MinAtar/Freeway-v1"}, {"target_return": 50.0, "eval_period_s": 20.0}),
    "seaquest": ({"id": "MinAtar/Seaquest-v1", "image_layout": "hwc"}, {"target_return": 20.0}),
    "spaceinvaders": ({"id": "MinAtar/SpaceInvaders-v1"}, {"target_return": 45.0}),
}


@pytest.mark.parametrize("game", sorted(_GAMES_BEFORE))
def test_each_minatar_config_loads_to_what_its_whole_file_did(game):
    env, run = _GAMES_BEFORE[game]
    before = from_dict({**_MINATAR_BEFORE, "env": env, "run": {**_RUN_BEFORE, **run}})
    assert load(CONFIGS / f"minatar-{game}.toml") == before
    assert "include" in (CONFIGS / f"minatar-{game}.toml").read_text()  # it does share the base


def test_every_config_where_the_cli_lists_them_is_a_runnable_one():
    """`qfleet train --help` lists deploy/configs/*.toml: a shared part (no env of its own) lives under parts/."""
    listed = sorted(CONFIGS.glob("*.toml"))
    assert len(listed) >= 13
    for path in listed:
        assert "id" in read_document(path).get("env", {}), f"{path.name} names no env: a part, not a config"
    assert (CONFIGS / "parts" / "minatar.toml").is_file()
    assert "env" not in read_document(CONFIGS / "parts" / "minatar.toml")


def _write(folder: Path, name: str, text: str) -> Path:
    path = folder / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def test_an_include_is_merged_table_by_table_under_the_including_file_and_the_overrides(tmp_path):
    _write(
        tmp_path,
        "shared/base.toml",
        '[env]\nid = "Acrobot-v1"\nkwargs = { a = 1, b = 2 }\n[learner]\nlr = 0.01\nbatch_size = 32\n[run]\nseed = 4\n',
    )
    game = _write(tmp_path, "game.toml", 'include = "shared/base.toml"\n[env.kwargs]\nb = 3\n[learner]\nlr = 0.002\n')
    c = load(game)
    assert c.env.id == "Acrobot-v1" and c.env.kwargs == {"a": 1, "b": 3}  # a table in both: key by key
    assert c.learner.lr == 0.002 and c.learner.batch_size == 32  # the includer's key wins, the base's others stay
    assert c.run.seed == 4 and c.replay == Config().replay  # a section only the base sets; one neither does
    assert load(game, ["learner.batch_size=64", "env.kwargs.a=5"]).learner.batch_size == 64
    assert load(game, ["env.kwargs.a=5"]).env.kwargs == {"a": 5, "b": 3}  # --set over both files
    # A base of a base: the nearest file wins.
    top = _write(tmp_path, "top.toml", 'include = "game.toml"\n[learner]\nbatch_size = 16\n')
    assert (load(top).learner.lr, load(top).learner.batch_size, load(top).run.seed) == (0.002, 16, 4)


def test_the_include_path_is_relative_to_the_including_file_not_the_working_directory(tmp_path, monkeypatch):
    _write(tmp_path, "a/b/base.toml", "[run]\nseed = 9\n")
    game = _write(tmp_path, "a/game.toml", 'include = "b/base.toml"\n')
    monkeypatch.chdir(tmp_path / "a" / "b")  # "b/base.toml" from here does not exist
    assert load(game).run.seed == 9


@pytest.mark.parametrize(
    "files, names",
    [
        ({"game.toml": 'include = "nope.toml"\n'}, ["nope.toml", "included by", "game.toml", "not found"]),
        ({"game.toml": 'include = "bad.toml"\n', "bad.toml": "[run\nseed = "}, ["bad.toml", "not valid TOML"]),
        ({"game.toml": 'include = "."\n'}, ["is a directory"]),
        ({"game.toml": "include = 3\n"}, ["game.toml", "include: expected the path of a TOML file", "3"]),
        ({"game.toml": 'include = ""\n'}, ["game.toml", "include: expected the path"]),
        ({"game.toml": 'include = "game.toml"\n'}, ["game.toml", "a cycle"]),
        (
            {"game.toml": 'include = "b.toml"\n', "b.toml": 'include = "./game.toml"\n'},
            ["b.toml", "a cycle", "game.toml -> ", "b.toml -> "],
        ),
        (
            {
                "game.toml": 'include = "b.toml"\n',
                "b.toml": 'include = "c.toml"\n',
                "c.toml": 'include = "d.toml"\n',
                "d.toml": 'include = "e.toml"\n',
                "e.toml": "[run]\nseed = 1\n",
            },
            ["d.toml", "at most 4 files deep"],
        ),
        # An unknown key or section names the file it is in, base or includer.
        (
            {"game.toml": 'include = "b.toml"\n', "b.toml": "[learner]\nlrr = 1\n"},
            ["b.toml", "learner.lrr", "unknown key"],
        ),
        (
            {"game.toml": 'include = "b.toml"\n[lerner]\nlr = 1\n', "b.toml": ""},
            ["game.toml: lerner", "unknown section"],
        ),
        ({"game.toml": '[run]\ninclude = "b.toml"\n'}, ["game.toml: run.include", "unknown key"]),  # top level only
        # Values are checked once merged: the base's bad value is refused as any is, naming its key.
        ({"game.toml": 'include = "b.toml"\n', "b.toml": "[learner]\nlr = -1\n"}, ["learner.lr", "must be in"]),
    ],
)
def test_a_bad_include_is_one_clear_error_naming_the_file(tmp_path, files, names):
    for name, text in files.items():
        _write(tmp_path, name, text)
    with pytest.raises(ConfigError) as info:
        load(tmp_path / "game.toml")
    for name in names:
        assert name in str(info.value), str(info.value)


def test_a_chain_of_four_files_is_allowed(tmp_path):
    for name, base in (("game", "b"), ("b", "c"), ("c", "d")):
        _write(tmp_path, f"{name}.toml", f'include = "{base}.toml"\n')
    _write(tmp_path, "d.toml", "[run]\nseed = 7\n")
    assert load(tmp_path / "game.toml").run.seed == 7


# -- to_toml ----------------------------------------------------------------------------


@pytest.mark.parametrize("path", sorted(CONFIGS.glob("*.toml")), ids=lambda p: p.stem)
def test_to_toml_reads_back_to_the_same_config_for_every_shipped_one(path, tmp_path):
    config = load(path)
    text = to_toml(config)
    written = tmp_path / "merged.toml"
    written.write_text(text)
    assert load(written) == config
    assert "include" not in tomllib.loads(text)  # merged: one file, whole
    assert set(tomllib.loads(text)) == set(config.to_dict())  # every section, every key
    assert all(set(v) == set(config.to_dict()[k]) for k, v in tomllib.loads(text).items())


def test_to_toml_by_hand():
    text = to_toml(load(None, ["learner.hidden=[8, 4]", "env.kwargs.max_episode_steps=50", "learner.lr=1e-05"]))
    assert text.startswith('[env]\nid = "CartPole-v1"\nkwargs = {max_episode_steps = 50}\n')
    assert "\nhidden = [8, 4]\n" in text and "\nlr = 1e-05\n" in text and "\ndueling = false\n" in text
    assert "\n\n[actors]\n" in text and "\ncollector_resources = {}\n" in text


_TEXT = st.text(st.characters(exclude_categories=("Cs",)), max_size=12)  # any string TOML holds (no lone surrogates)
_SCALAR = st.one_of(
    st.booleans(), st.integers(-(2**63), 2**63 - 1), st.floats(allow_nan=False, allow_infinity=False), _TEXT
)


@settings(max_examples=200, deadline=None)
@given(env_id=_TEXT, kwargs=st.dictionaries(_TEXT, _SCALAR, max_size=4), tracking_experiment=_TEXT)
def test_to_toml_round_trips_any_strings_and_tables(env_id, kwargs, tracking_experiment):
    config = from_dict({"env": {"id": env_id, "kwargs": kwargs}, "run": {"tracking_experiment": tracking_experiment}})
    assert from_dict(tomllib.loads(to_toml(config))) == config
