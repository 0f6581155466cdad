"""Small worlds with exact models: the course's 4x3 grid world and a chain MDP. More: docs/modules.md."""

from __future__ import annotations

import bisect
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from common.mdp.exact import ExactModel
from common.mdp.planning import MDP, value_iteration

Outcome = tuple[float, int, float]  # (probability, next state, reward)

ACTION_NAMES = ("N", "E", "S", "W")
# Unit moves (d_col, d_row) of N, E, S, W.
MOVES = ((0, 1), (1, 0), (0, -1), (-1, 0))
# How the policy grid shows an exit cell (its value in the values grid is its reward).
EXIT_NAME = "exit"

DEFAULT_LAYOUT = (
    ".  .  .  +1",
    ".  #  .  -1",
    "S  .  .  .",
)


class LayoutError(ValueError):
    """A grid layout that cannot be parsed or has no start / exit."""


# ---------------------------------------------------------------- world descriptions


class _World:
    """A finite world given by `outcomes(state, action)`; subclasses define the fields below."""

    num_states: int
    num_actions: int
    terminal_state: int
    start_state: int

    def outcomes(self, state: int, action: int) -> list[Outcome]:
        raise NotImplementedError

    def to_mdp(self, gamma: float) -> MDP:
        """The exact tabular MDP: expected rewards, and the terminal state absorbing with reward 0."""
        S, A = self.num_states, self.num_actions
        T = np.zeros((S, A, S))
        R = np.zeros((S, A))
        for s in range(S):
            for a in range(A):
                for p, s2, r in self.outcomes(s, a):
                    T[s, a, s2] += p
                    R[s, a] += p * r
        terminal = np.zeros(S, dtype=bool)
        terminal[self.terminal_state] = True
        return MDP(T, R, terminal, gamma)


def _parse_layout(layout: Sequence[str]) -> tuple[dict[tuple[int, int], str | float], int, int]:
    """Whitespace-separated tokens, top row first -> {(col, row): '.' | '#' | 'S' | exit reward}."""
    rows = [line.split() for line in layout]
    if not rows or not rows[0]:
        raise LayoutError("layout is empty")
    width, height = len(rows[0]), len(rows)
    grid: dict[tuple[int, int], str | float] = {}
    for i, tokens in enumerate(rows):
        row = height - i
        if len(tokens) != width:
            raise LayoutError(f"layout row {row} (line {i + 1}) has {len(tokens)} cells, the first has {width}")
        for j, token in enumerate(tokens):
            col = j + 1
            if token in (".", "#", "S"):
                grid[col, row] = token
            else:
                try:
                    grid[col, row] = float(token)
                except ValueError:
                    raise LayoutError(
                        f"layout cell ({col},{row}): {token!r} is not '.', '#', 'S' or an exit reward"
                    ) from None
    return grid, width, height


@dataclass(frozen=True, eq=False)
class GridWorld(_World):
    """The grid world's description; `to_mdp(gamma)` gives its exact model."""

    noise: float = 0.2
    """Probability mass moved off the intended direction, split evenly between the two sides."""
    living_reward: float = 0.0
    """Reward of every step taken outside an exit cell."""
    layout: Sequence[str] = DEFAULT_LAYOUT
    """Rows, top row first, of whitespace-separated cells: '.' free, '#' wall, 'S' start, a number an exit paying it."""

    width: int = field(init=False)
    height: int = field(init=False)
    cells: tuple[tuple[int, int], ...] = field(init=False, repr=False)
    exits: dict[int, float] = field(init=False, repr=False)
    _index: dict[tuple[int, int], int] = field(init=False, repr=False)  # (col, row) -> state

    def __post_init__(self) -> None:
        if not 0.0 <= self.noise <= 1.0:
            raise ValueError(f"noise must be in [0, 1], got {self.noise!r}")
        if not np.isfinite(self.living_reward):
            raise ValueError(f"living_reward must be finite, got {self.living_reward!r}")
        grid, width, height = _parse_layout(self.layout)
        cells = tuple(sorted((c for c, kind in grid.items() if kind != "#"), key=lambda c: (c[1], c[0])))
        index = {cell: s for s, cell in enumerate(cells)}
        starts = [index[c] for c, kind in grid.items() if kind == "S"]
        exits = {index[c]: float(kind) for c, kind in grid.items() if isinstance(kind, float)}
        if len(starts) != 1:
            raise LayoutError(f"layout needs exactly one start cell 'S', found {len(starts)}")
        if not exits:
            raise LayoutError("layout needs at least one exit cell (a number)")
        set_ = object.__setattr__
        set_(self, "layout", tuple(self.layout))
        set_(self, "width", width)
        set_(self, "height", height)
        set_(self, "cells", cells)
        set_(self, "exits", exits)
        set_(self, "_index", index)
        set_(self, "num_states", len(cells) + 1)
        set_(self, "num_actions", len(MOVES))
        set_(self, "terminal_state", len(cells))
        set_(self, "start_state", starts[0])

    # -- indexing

    def state_of(self, col: int, row: int) -> int:
        """The state index of cell (col, row); KeyError for a wall or a cell off the grid."""
        try:
            return self._index[col, row]
        except KeyError:
            raise KeyError(f"({col},{row}) is a wall or off the {self.width}x{self.height} grid") from None

    def cell_of(self, state: int) -> tuple[int, int]:
        """(col, row) of a non-terminal state."""
        if not 0 <= state < len(self.cells):
            raise KeyError(f"state {state} is not a cell (the terminal state is {self.terminal_state})")
        return self.cells[state]

    def is_exit(self, state: int) -> bool:
        return state in self.exits

    # -- dynamics

    def _move(self, state: int, action: int) -> int:
        col, row = self.cells[state]
        dc, dr = MOVES[action]
        return self._index.get((col + dc, row + dr), state)  # wall or edge: stay

    def outcomes(self, state: int, action: int) -> list[Outcome]:
        if not 0 <= action < self.num_actions:
            raise ValueError(f"action {action} outside 0..{self.num_actions - 1}")
        if state == self.terminal_state:
            return [(1.0, state, 0.0)]
        if state in self.exits:
            return [(1.0, self.terminal_state, self.exits[state])]
        left, right = (action - 1) % 4, (action + 1) % 4
        candidates = [(1.0 - self.noise, action), (self.noise / 2, left), (self.noise / 2, right)]
        return [(p, self._move(state, a), self.living_reward) for p, a in candidates if p > 0]

    # -- display

    def format_grid(self, text_of: Callable[[int], str]) -> str:
        """One line per row, top row first; walls '#', each cell `text_of(state)`, right-aligned."""
        texts = {s: text_of(s) for s in range(len(self.cells))}
        width = max(max(len(t) for t in texts.values()), 1)
        lines = []
        for row in range(self.height, 0, -1):
            parts = []
            for col in range(1, self.width + 1):
                s = self._index.get((col, row))
                parts.append(("#" if s is None else texts[s]).rjust(width))
            lines.append("  ".join(parts))
        return "\n".join(lines)

    def format_values(self, V: np.ndarray, decimals: int = 2) -> str:
        return self.format_grid(lambda s: f"{V[s]:+.{decimals}f}")

    def format_policy(self, policy: np.ndarray) -> str:
        """Action letters; exit cells show their reward (e.g. +1)."""
        return self.format_grid(lambda s: f"{self.exits[s]:+g}" if s in self.exits else ACTION_NAMES[int(policy[s])])

    def values_by_cell(self, V: np.ndarray) -> dict[str, float]:
        """{"col,row": V} over every non-wall cell."""
        return {f"{c},{r}": float(V[s]) for s, (c, r) in enumerate(self.cells)}


@dataclass(frozen=True, eq=False)
class Chain(_World):
    """A chain where exploration matters.

    Positions 0..length-1 and a terminal state (index `length`); the episode
    starts at 0. Action 0 (back) pays `small_reward` and returns to 0.
    Action 1 (right) moves one position right with reward 0; at the far end
    it pays `large_reward` and ends the episode. With probability `slip` the
    other action happens instead. A myopic agent settles for the small reward;
    the optimum walks right (Q*(i, right) = gamma^(length-1-i) * large_reward
    without slip, when that beats small_reward / (1 - gamma)).
    """

    length: int = 10
    """Number of non-terminal positions."""
    small_reward: float = 0.01
    """Reward of the back action."""
    large_reward: float = 10.0
    """Reward of moving right off the far end."""
    slip: float = 0.0
    """Probability that the other action is taken."""

    def __post_init__(self) -> None:
        if self.length < 1:
            raise ValueError(f"length must be >= 1, got {self.length}")
        if not 0.0 <= self.slip <= 1.0:
            raise ValueError(f"slip must be in [0, 1], got {self.slip!r}")
        object.__setattr__(self, "num_states", self.length + 1)
        object.__setattr__(self, "num_actions", 2)
        object.__setattr__(self, "terminal_state", self.length)
        object.__setattr__(self, "start_state", 0)

    def _effect(self, state: int, action: int) -> tuple[int, float]:
        if action == 0:
            return 0, self.small_reward
        if state == self.length - 1:
            return self.terminal_state, self.large_reward
        return state + 1, 0.0

    def outcomes(self, state: int, action: int) -> list[Outcome]:
        if action not in (0, 1):
            raise ValueError(f"action {action} outside 0..1")
        if state == self.terminal_state:
            return [(1.0, state, 0.0)]
        taken = [(1.0 - self.slip, action), (self.slip, 1 - action)]
        return [(p, *self._effect(state, a)) for p, a in taken if p > 0]


# ---------------------------------------------------------------- Gymnasium envs


class WorldEnv(gym.Env):
    """A Gymnasium env that samples a `_World`'s outcomes; one-hot observations over all states."""

    metadata = {"render_modes": ["ansi"]}

    def __init__(self, world: _World, render_mode: str | None = None, exploring_starts: bool = False) -> None:
        self.world = world
        # Exploring starts: each episode begins in a uniformly random
        # non-terminal state, so rarely reached states are learned as well.
        self.exploring_starts = exploring_starts
        S, A = world.num_states, world.num_actions
        self.observation_space = gym.spaces.Box(0.0, 1.0, (S,), np.float32)
        self.action_space = gym.spaces.Discrete(A)
        self.render_mode = render_mode
        self._observations = np.eye(
            S, dtype=np.float32
        )  # state s's observation: row s (one-hot; a subclass may draw them)
        # Per (s, a): cumulative probabilities, next states and rewards of the outcomes.
        self._table = [[self._compile(world.outcomes(s, a)) for a in range(A)] for s in range(S)]
        self._state = world.terminal_state  # until reset
        self._models: dict[float, ExactModel] = {}

    @staticmethod
    def _compile(outcomes: list[Outcome]) -> tuple[list[float], list[int], list[float]]:
        cdf = np.cumsum([p for p, _, _ in outcomes]).tolist()
        return cdf, [s for _, s, _ in outcomes], [r for _, _, r in outcomes]

    def _obs(self, state: int) -> np.ndarray:
        return self._observations[state].copy()

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Start at options["state"] (any non-terminal state) if given, else at a
        random non-terminal state (exploring starts) or the world's start state."""
        super().reset(seed=seed)
        state = self.world.start_state
        if self.exploring_starts:
            # The terminal state is the last index: draw among the others.
            state = int(self.np_random.integers(self.world.terminal_state))
        if options and "state" in options:
            state = int(options["state"])
            if not 0 <= state < self.world.num_states or state == self.world.terminal_state:
                raise ValueError(f"reset: state {state} is not a non-terminal state")
        self._state = state
        return self._obs(state), {"state": state}

    def step(self, action):
        if self._state == self.world.terminal_state:
            raise RuntimeError("step() after the episode terminated; call reset()")
        cdf, next_states, rewards = self._table[self._state][int(action)]
        i = min(bisect.bisect_right(cdf, self.np_random.random()), len(next_states) - 1)
        self._state = next_states[i]
        terminated = self._state == self.world.terminal_state
        return self._obs(self._state), float(rewards[i]), terminated, False, {"state": self._state}

    # -- exact model

    def exact_mdp(self, gamma: float) -> MDP:
        return self.world.to_mdp(gamma)

    def all_observations(self) -> tuple[np.ndarray, np.ndarray]:
        """(observations (k, ...), state indices (k,)) of every non-terminal state."""
        states = np.array([s for s in range(self.world.num_states) if s != self.world.terminal_state])
        return self._observations[states].copy(), states

    def exact_model(self, gamma: float) -> ExactModel:
        """The exact MDP with Q* (cached per gamma)."""
        if gamma not in self._models:
            mdp = self.exact_mdp(gamma)
            observations, states = self.all_observations()
            self._models[gamma] = ExactModel(mdp, observations, states, value_iteration(mdp, tol=1e-10).Q)
        return self._models[gamma]


class GridWorldEnv(WorldEnv):
    """The grid world as a Gymnasium env (see the module docstring); `qfleet/GridWorld-v0`.

    reset(options={"cell": (col, row)}) starts in a given cell.
    """

    def __init__(
        self,
        noise: float = 0.2,
        living_reward: float = 0.0,
        layout: Sequence[str] = DEFAULT_LAYOUT,
        render_mode: str | None = None,
        exploring_starts: bool = False,
    ) -> None:
        self.grid = GridWorld(noise=noise, living_reward=living_reward, layout=layout)
        super().__init__(self.grid, render_mode, exploring_starts)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        if options and "cell" in options:
            col, row = options["cell"]
            options = {**options, "state": self.grid.state_of(col, row)}
        return super().reset(seed=seed, options=options)

    def render(self) -> str:
        if self._state == self.grid.terminal_state:
            return "(terminal)"
        return self.grid.format_grid(lambda s: "A" if s == self._state else ".")


class GridWorldPixelsEnv(GridWorldEnv):
    """The grid world seen as a picture; `qfleet/GridWorldPixels-v0`.

    The same world, dynamics and exact Q* as GridWorldEnv, but each
    observation is a grey (H, W, 1) uint8 image, `cell_pixels` pixels per cell:
    walls grey (96), the +exits light (176), the -exits dark (48), the agent
    white (255) over its cell. The terminal state shows no agent. Every state
    has its own picture, so Q* is a function of the pixels, and a job's
    q_error is measured from them.
    """

    WALL, GOOD_EXIT, BAD_EXIT, AGENT = 96, 176, 48, 255

    def __init__(self, cell_pixels: int = 3, **kwargs) -> None:
        super().__init__(**kwargs)
        if not 1 <= cell_pixels <= 16:
            raise ValueError(f"cell_pixels must be in [1, 16], got {cell_pixels}")
        g, k = self.grid, cell_pixels
        self.cell_pixels = k
        self.observation_space = gym.spaces.Box(0, 255, (g.height * k, g.width * k, 1), np.uint8)
        background = np.zeros((g.height * k, g.width * k, 1), np.uint8)
        occupied = set(g.cells)
        for row in range(1, g.height + 1):
            for col in range(1, g.width + 1):
                if (col, row) not in occupied:
                    self._paint(background, col, row, self.WALL)
        for state, reward in g.exits.items():
            self._paint(background, *g.cells[state], self.GOOD_EXIT if reward > 0 else self.BAD_EXIT)
        self._observations = np.stack([self._picture(background, s) for s in range(g.num_states)])  # (S, H, W, 1) uint8

    def _paint(self, image: np.ndarray, col: int, row: int, value: int) -> None:
        k, top = self.cell_pixels, (self.grid.height - row) * self.cell_pixels  # row 1 is the bottom one
        image[top : top + k, (col - 1) * k : col * k] = value

    def _picture(self, background: np.ndarray, state: int) -> np.ndarray:
        image = background.copy()
        if state != self.grid.terminal_state:
            self._paint(image, *self.grid.cells[state], self.AGENT)
        return image


class ChainEnv(WorldEnv):
    """The chain (see `Chain`) as a Gymnasium env; `qfleet/Chain-v0`. Actions: 0 back, 1 right."""

    def __init__(
        self,
        length: int = 10,
        small_reward: float = 0.01,
        large_reward: float = 10.0,
        slip: float = 0.0,
        render_mode: str | None = None,
    ) -> None:
        self.chain = Chain(length=length, small_reward=small_reward, large_reward=large_reward, slip=slip)
        super().__init__(self.chain, render_mode)

    def render(self) -> str:
        return "".join("A" if s == self._state else "-" for s in range(self.chain.length))
