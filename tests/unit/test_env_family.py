"""An env family is a plug-in: one defined in this module alone (its own env, under an id no other family
claims), registered with one call, trains with --local in this process, and its eval cap is the one the
evaluator and qfleet eval both play to (common/envs/family.py)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import qfleet
from common.envs import EnvError, GymnasiumFamily, families, family_of, register_family
from common.envs.registry import MAX_EVAL_STEPS

TOY_ID = "toyfamily/Lights-v0"
LIGHTS = 3
EPISODE_STEPS = 200  # the env's own end of an episode (it truncates; no registered time limit)
EVAL_CAP = 25  # the family's cap on an evaluation episode: far below both


class Lights(gym.Env):
    """One of three lights is lit (the observation); pressing its button (the action of the same
    index) pays 1, any other button 0, and the next light is drawn at random. A greedy policy scores
    one point a step exactly when it presses the lit button for every light."""

    observation_space = gym.spaces.Discrete(LIGHTS)
    action_space = gym.spaces.Discrete(LIGHTS)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._t, self._light = 0, int(self.np_random.integers(LIGHTS))
        return self._light, {}

    def step(self, action):
        reward = float(int(action) == self._light)
        self._t += 1
        self._light = int(self.np_random.integers(LIGHTS))
        return self._light, reward, False, self._t >= EPISODE_STEPS, {}


class ToyFamily(GymnasiumFamily):
    """Its ids registered on first use (as MinAtar's are), and an evaluation capped at EVAL_CAP steps."""

    name = "toy"

    def owns(self, env_id: str) -> bool:
        return env_id.startswith("toyfamily/")

    def registered_id(self, env_id: str) -> str:
        if env_id != TOY_ID:
            raise EnvError(f"env {env_id!r}: the toy family has only {TOY_ID}")
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=Lights)
        return env_id

    def eval_cap(self, env_id: str) -> int:
        return EVAL_CAP


register_family(ToyFamily())


def test_the_family_claims_its_ids_and_leaves_the_others_to_theirs():
    assert families()[0] == "toy" and families()[-1] == "gymnasium"  # asked before the families it came after
    assert family_of(TOY_ID).name == "toy"
    for env_id, name in [("CartPole-v1", "gymnasium"), ("ALE/Pong-v5", "atari"), ("MinAtar/Breakout-v1", "minatar")]:
        assert family_of(env_id).name == name
    # Without the family's say an evaluation would run to the env's own end (200 steps), not stop at 25.
    assert GymnasiumFamily.eval_cap(family_of(TOY_ID), TOY_ID) == MAX_EVAL_STEPS


def test_what_is_not_a_family_is_refused_naming_what_it_lacks():
    class Half:
        name = "half"

        def owns(self, env_id):
            return False

    with pytest.raises(TypeError, match="not an EnvFamily: it lacks .*eval_cap"):
        register_family(Half())  # type: ignore[arg-type]
    assert "half" not in families()


def test_a_toy_family_trains_with_local_and_both_players_stop_at_its_eval_cap(tmp_path):
    overrides = [
        f"env.id={TOY_ID}",
        "actors.envs_per_collector=4",
        "actors.n_step=1",
        "actors.gamma=0.5",  # Q(lit button) - Q(other) = 1 of about 2.5: learned in a few hundred updates
        "replay.min_size=256",
        "replay.prioritized=false",
        "learner.hidden=[32]",
        "learner.batch_size=64",
        "learner.lr=1e-2",
        "run.local_eval_every=50",
        "run.eval_episodes=4",
        "run.confirm_episodes=8",
        f"run.target_return={EVAL_CAP}",  # every step of a capped episode right
        "run.max_env_steps=200000",
        "run.max_wall_s=90",
    ]
    run = qfleet.train(qfleet.load_config(None, overrides), out=tmp_path / "run", local=True, quiet=True)
    summary = run.summary
    # The evaluator's episodes ended at the family's cap: an optimal policy scores the cap, not 200.
    assert summary["solved"], summary
    assert summary["final_eval_return"] == EVAL_CAP
    assert summary["solve"]["confirmation"]["policy_version"] > 0  # by a trained network, not the first one
    # It learned: the greedy action is the lit button for every light (a fresh network's chance: 1 in 27).
    assert run.policy().act(np.arange(LIGHTS)).tolist() == list(range(LIGHTS))
    # qfleet eval plays to the same cap.
    evaluation = qfleet.evaluate(run, episodes=5, epsilon=0.0)
    assert evaluation.lengths.tolist() == [EVAL_CAP] * 5 and evaluation.capped.all()
    assert evaluation.returns.tolist() == [float(EVAL_CAP)] * 5
