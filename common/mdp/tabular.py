"""Single-process reference learners: TD(0), Q-learning, SARSA and linear fitted Q-learning. More: docs/modules.md."""

from __future__ import annotations

import bisect
import math
from collections.abc import Callable, Iterator
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from common.mdp.planning import MDP

Schedule = Callable[[int], float]


# ---------------------------------------------------------------- schedules and helpers


def constant_lr(alpha: float) -> Schedule:
    """alpha at every count."""
    return lambda n: alpha


def polynomial_lr(start: float, power: float, scale: float = 1.0) -> Schedule:
    """start / (1 + n / scale) ** power: power in (0.5, 1] meets the Robbins-Monro conditions."""
    return lambda n: start / (1.0 + n / scale) ** power


def _schedule(value: float | Schedule) -> Schedule:
    return value if callable(value) else constant_lr(float(value))


def epsilon_greedy(q_values: np.ndarray, epsilon: float, rng: np.random.Generator) -> int:
    """A uniformly random action with probability epsilon, else argmax (lowest index on ties).

    Its distribution is `common.mdp.planning.epsilon_greedy_policy`'s row.
    """
    if rng.random() < epsilon:
        return int(rng.integers(len(q_values)))
    return int(q_values.argmax())


def num_states_of(env: gym.Env[Any, Any]) -> int:
    """Size of a Discrete observation space or length of a one-hot Box one."""
    space = env.observation_space
    if isinstance(space, gym.spaces.Discrete):
        return int(space.n)
    if isinstance(space, gym.spaces.Box) and len(space.shape) == 1:
        return int(space.shape[0])
    raise ValueError(f"observation space {space} is neither Discrete nor a one-hot Box")


def num_actions_of(env: gym.Env[Any, Any]) -> int:
    """Size of a Discrete action space."""
    space = env.action_space
    if isinstance(space, gym.spaces.Discrete):
        return int(space.n)
    raise ValueError(f"action space {space} is not Discrete")


def state_index(obs: Any) -> int:
    """The state of a one-hot observation vector or an integer observation."""
    if isinstance(obs, np.ndarray) and obs.ndim == 1:
        return int(obs.argmax())
    return int(obs)


class Budget:
    """How long a learner runs: until `num_steps` steps or `num_episodes` finished episodes, whichever comes first.

    Either may be math.inf (no limit of that kind), not both. Iterating yields
    the step numbers 0, 1, 2, ...; the loop calls end_episode() when an
    episode terminates or is truncated.
    """

    def __init__(self, num_steps: float, num_episodes: float) -> None:
        if math.isinf(num_steps) and math.isinf(num_episodes):
            raise ValueError("give num_steps or num_episodes (or both); neither bounds the run")
        if not (num_steps >= 1 and num_episodes >= 1):
            raise ValueError(f"num_steps and num_episodes must be >= 1, got {num_steps} and {num_episodes}")
        self.num_steps, self.num_episodes = num_steps, num_episodes
        self.steps = self.episodes = 0

    def __iter__(self) -> Iterator[int]:
        while self.steps < self.num_steps and self.episodes < self.num_episodes:
            yield self.steps
            self.steps += 1

    def end_episode(self) -> None:
        self.episodes += 1


def _first_reset(env: gym.Env[Any, Any], rng: np.random.Generator) -> Any:
    obs, _ = env.reset(seed=int(rng.integers(2**31)))
    return obs


def _step(env: gym.Env[Any, Any], action: int) -> tuple[Any, float, bool, bool]:
    """env.step(action) as (next_obs, reward, terminated, truncated)."""
    next_obs, reward, terminated, truncated, _ = env.step(action)
    return next_obs, float(reward), bool(terminated), bool(truncated)


def _next_start(env: gym.Env[Any, Any], budget: Budget, next_obs: Any, ended: bool) -> Any:
    """The observation the next step starts from: after an episode's end
    (terminated or truncated) the first of a new episode, else next_obs."""
    if ended:
        budget.end_episode()
        next_obs, _ = env.reset()
    return next_obs


def _q_table(env: gym.Env[Any, Any]) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """A zero Q table (S, A) for env, and its per-(s, a) update counts."""
    shape = (num_states_of(env), num_actions_of(env))
    return np.zeros(shape), np.zeros(shape, dtype=np.int64)


# ---------------------------------------------------------------- an env over an MDP


class MDPEnv(gym.Env):
    """Samples an `MDP` directly: integer observations (Discrete(S)), reward R[s, a].

    Episodes start in `start_state` (or reset(options={"state": s})) and
    terminate on entering a terminal state; an MDP without terminal states
    runs forever (wrap it in gymnasium's TimeLimit to truncate).
    """

    def __init__(self, mdp: MDP, start_state: int = 0) -> None:
        if mdp.terminal[start_state]:
            raise ValueError(f"start state {start_state} is terminal")
        self.mdp = mdp
        self.start_state = start_state
        self.observation_space = gym.spaces.Discrete(mdp.num_states)
        self.action_space = gym.spaces.Discrete(mdp.num_actions)
        self._state = start_state
        self._cdf = np.cumsum(mdp.T, axis=2).tolist()  # per (s, a), for bisect

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[int, dict[str, Any]]:
        super().reset(seed=seed)
        self._state = int(options["state"]) if options and "state" in options else self.start_state
        return self._state, {}

    def step(self, action: int) -> tuple[int, float, bool, bool, dict[str, Any]]:
        s, a = self._state, int(action)
        reward = float(self.mdp.R[s, a])
        cdf = self._cdf[s][a]
        self._state = min(bisect.bisect_right(cdf, self.np_random.random()), len(cdf) - 1)
        return self._state, reward, bool(self.mdp.terminal[self._state]), False, {}


# ---------------------------------------------------------------- prediction


def td0(
    env: gym.Env[Any, Any],
    policy: np.ndarray,
    *,
    num_steps: float = math.inf,
    num_episodes: float = math.inf,
    gamma: float,
    lr: float | Schedule,
    rng: np.random.Generator,
    lr_per_pair: bool = True,
) -> np.ndarray:
    """TD(0) evaluation of `policy` ((S,) actions or (S, A) probabilities); returns V (S,).

    V(s) <- V(s) + alpha * (r + gamma * V(s') - V(s)), with V(s') = 0 when the step terminated.
    """
    S = num_states_of(env)
    A = num_actions_of(env)
    probs = np.asarray(policy)
    if probs.ndim == 1:
        probs = np.eye(A)[probs]
    if probs.shape != (S, A):
        raise ValueError(
            f"policy must be (S,) actions or (S, A) = {(S, A)} probabilities, got shape {np.shape(policy)}"
        )
    cdf = np.cumsum(probs, axis=1).tolist()
    lr = _schedule(lr)
    V = np.zeros(S)
    visits = np.zeros(S, dtype=np.int64)

    budget = Budget(num_steps, num_episodes)
    s = state_index(_first_reset(env, rng))
    for step in budget:
        a = min(bisect.bisect_right(cdf[s], rng.random()), len(cdf[s]) - 1)
        next_obs, reward, terminated, truncated = _step(env, a)
        s2 = state_index(next_obs)

        # Bootstrap unless terminated: a truncated episode's next state still has a value.
        target = reward + (0.0 if terminated else gamma * V[s2])
        alpha = lr(visits[s] if lr_per_pair else step)
        V[s] += alpha * (target - V[s])
        visits[s] += 1

        s = state_index(_next_start(env, budget, next_obs, terminated or truncated))
    return V


# ---------------------------------------------------------------- control


def q_learning(env: gym.Env[Any, Any], **settings: Any) -> np.ndarray:
    """Tabular Q-learning with an epsilon-greedy behaviour policy; returns Q (S, A).

    Q(s, a) <- Q(s, a) + alpha * (r + gamma * max_a' Q(s', a') - Q(s, a)).
    The settings are `td_control`'s; epsilon may be a schedule of the step number.
    """
    return td_control(env, on_policy=False, **settings)


def sarsa(env: gym.Env[Any, Any], **settings: Any) -> np.ndarray:
    """On-policy SARSA; returns Q (S, A).

    Q(s, a) <- Q(s, a) + alpha * (r + gamma * Q(s', a') - Q(s, a)), where a' is
    the epsilon-greedy action that is then actually taken in s'. With a fixed
    epsilon it converges to Q of the epsilon-greedy policy of its own Q. The
    settings are `td_control`'s.
    """
    return td_control(env, on_policy=True, **settings)


def td_control(
    env: gym.Env[Any, Any],
    *,
    on_policy: bool,
    num_steps: float = math.inf,
    num_episodes: float = math.inf,
    gamma: float,
    lr: float | Schedule,
    epsilon: float | Schedule,
    rng: np.random.Generator,
    lr_per_pair: bool = True,
) -> np.ndarray:
    """One-step TD control with an epsilon-greedy behaviour policy; returns Q (S, A). It bootstraps
    from the action it takes next in s' (on_policy: SARSA) or from max_a' Q(s', a') (Q-learning).

    The step size is lr of the pair's update count (lr_per_pair) or of the step number; either
    may be a constant. Each action is drawn where the learner first needs it, so Q-learning draws
    a' after the update of (s, a) (from the updated Q), SARSA before it.
    """
    lr, eps = _schedule(lr), _schedule(epsilon)
    Q, visits = _q_table(env)

    budget = Budget(num_steps, num_episodes)
    s = state_index(_first_reset(env, rng))
    a = epsilon_greedy(Q[s], eps(0), rng)
    for step in budget:
        next_obs, reward, terminated, truncated = _step(env, a)
        s2 = state_index(next_obs)
        a2 = epsilon_greedy(Q[s2], eps(step + 1), rng) if on_policy else -1
        bootstrap = Q[s2, a2] if on_policy else Q[s2].max()

        # Bootstrap unless terminated: a truncated episode's next state still has a value.
        target = reward + (0.0 if terminated else gamma * bootstrap)
        alpha = lr(visits[s, a] if lr_per_pair else step)
        Q[s, a] += alpha * (target - Q[s, a])
        visits[s, a] += 1

        ended = terminated or truncated
        s = state_index(_next_start(env, budget, next_obs, ended))
        # A new episode's first action is drawn in its first state; otherwise SARSA takes its a'.
        a = a2 if on_policy and not ended else epsilon_greedy(Q[s], eps(step + 1), rng)
    return Q


def one_hot_features(num_states: int, num_actions: int) -> Callable[[Any], np.ndarray]:
    """phi(obs) -> (A, S * A): row a is the one-hot of (s, a), flattened as s * A + a.

    With these features linear fitted Q-learning is tabular Q-learning, and
    theta.reshape(S, A) is the Q table.
    """
    eye = np.eye(num_states * num_actions)

    def phi(obs: Any) -> np.ndarray:
        s = state_index(obs)
        return eye[s * num_actions : (s + 1) * num_actions]

    return phi


def linear_q_learning(
    env: gym.Env[Any, Any],
    features: Callable[[Any], np.ndarray],
    num_features: int,
    *,
    num_steps: float = math.inf,
    num_episodes: float = math.inf,
    gamma: float,
    lr: float | Schedule,
    epsilon: float | Schedule,
    rng: np.random.Generator,
) -> np.ndarray:
    """Fitted Q-learning with Q(s, a) = theta . phi(s, a), by SGD on the squared TD error; returns theta.

    features(obs) is the (A, num_features) matrix of phi(s, a) for every a.
    Semi-gradient, as in DQN: the target r + gamma * max_a' Q(s', a') is held
    fixed, so the step is theta += alpha * delta * phi(s, a). lr is a schedule
    of the step number. Same rng, same stream of samples as `q_learning` with
    lr_per_pair=False.
    """
    lr, eps = _schedule(lr), _schedule(epsilon)
    theta = np.zeros(num_features)

    budget = Budget(num_steps, num_episodes)
    obs = _first_reset(env, rng)
    for step in budget:
        phi = features(obs)
        a = epsilon_greedy(phi @ theta, eps(step), rng)
        next_obs, reward, terminated, truncated = _step(env, a)

        # The target is a constant for the gradient; 0 bootstrap only when terminated.
        target = reward + (0.0 if terminated else gamma * (features(next_obs) @ theta).max())
        delta = target - phi[a] @ theta
        theta += lr(step) * delta * phi[a]

        obs = _next_start(env, budget, next_obs, terminated or truncated)
    return theta
