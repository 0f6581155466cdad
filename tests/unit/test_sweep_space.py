"""SPACE.toml: every key, choice and range end checked against the config schema before Ray starts."""

import pytest

from common.config import Config
from deploy.job.sweep.space import Param, SweepSpaceError, check_space, overrides_of, parse_space, read_space

BASE = {"env": {"id": "CartPole-v1"}}


def space(tmp_path, text: str):
    path = tmp_path / "space.toml"
    path.write_text(text)
    return read_space(path, BASE)


def test_nested_and_inline_tables_give_the_same_dotted_keys(tmp_path):
    params = space(
        tmp_path, "[learner.lr]\nloguniform = [1e-4, 1e-2]\n[replay]\nsamples_per_insert = { choice = [1, 2, 4] }\n"
    )
    assert params == [
        Param("learner.lr", "loguniform", (1e-4, 1e-2)),
        Param("replay.samples_per_insert", "choice", (1, 2, 4)),
    ]


@pytest.mark.parametrize(
    "text, words",
    [
        ("[learner.lrr]\nuniform = [0.1, 0.2]\n", ["learner.lrr", "unknown key"]),
        ("[learner.lr]\nnormal = [0.1, 0.2]\n", ["learner.lr.normal", "unknown distribution"]),
        ("[learner.lr]\nloguniform = [1e-2, 1e-4]\n", ["learner.lr", "low < high"]),
        ("[learner.lr]\nloguniform = [0, 1e-2]\n", ["learner.lr", "0 < low"]),
        ("[learner.batch_size]\nrandint = [64, 64]\n", ["learner.batch_size", "low < high"]),
        ("[learner.batch_size]\nrandint = [32.5, 64]\n", ["learner.batch_size", "integers"]),
        ("[actors.gamma]\nuniform = [0.9, 1.5]\n", ["actors.gamma = 1.5", "refused"]),
        ("[replay.samples_per_insert]\nchoice = [1, 1]\n", ["twice"]),
        ("[replay.samples_per_insert]\nchoice = []\n", ["non-empty"]),
        ("[learner.lr]\nuniform = [1e-4, 1e-2]\nchoice = [1]\n", ["one distribution"]),
        ("[learner]\nlr = 0.001\n", ["learner.lr", "expected a distribution"]),
        ("", ["names no parameter"]),
        ("[learner.lr\n", ["not valid TOML"]),
    ],
)
def test_a_bad_space_is_one_line_naming_the_key_and_the_problem(tmp_path, text, words):
    with pytest.raises(SweepSpaceError) as e:
        space(tmp_path, text)
    message = str(e.value)
    assert "\n" not in message
    for word in words:
        assert word in message


def test_every_choice_is_applied_to_the_base_config():
    # A choice the schema takes in isolation, one the base config's cross-field rules refuse.
    params = parse_space({"learner": {"batch_size": {"choice": [32, 100_000]}}})
    with pytest.raises(SweepSpaceError, match=r"learner.batch_size = 100000 is refused"):
        check_space(params, BASE)


def test_a_missing_space_file_is_named(tmp_path):
    with pytest.raises(SweepSpaceError, match="not found"):
        read_space(tmp_path / "nope.toml", BASE)


def test_sampled_values_become_overrides_the_config_takes():
    from common.config import apply_overrides, from_dict

    sets = overrides_of(
        {"learner.lr": 0.00123, "env.id": "Acrobot-v1", "run.stop_on_target": False, "replay.samples_per_insert": 4}
    )
    config: Config = from_dict(apply_overrides(BASE, sets))
    assert (config.learner.lr, config.env.id, config.run.stop_on_target, config.replay.samples_per_insert) == (
        0.00123,
        "Acrobot-v1",
        False,
        4,
    )
