"""The environment registry: every fact the rest of the project needs about a supported env.

Adding an environment is one :func:`register_env` call with an :class:`EnvSpec`: its actions, time
limit, success rule, exact-state route, the words the guided demo uses for it, the paper table it
is read against, its render hooks, the colours of its outcomes and its training presets all live
there, and every other module reads them from it (docs/EXTENDING.md).
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from xrl_core.registry import Registry

# Offscreen rendering: pygame must pick the dummy video driver before it is first imported.
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

OutcomeFn = Callable[[bool, bool, float], str]
SUCCESS_RULES = ("return_at_least", "terminated", "truncated")
GOOD, BAD, NEUTRAL_COLOR = (0, 158, 115), (213, 94, 0), (110, 110, 110)  # Okabe-Ito green, vermillion; grey
DEFAULT_OUTCOME_COLORS = {"time limit": NEUTRAL_COLOR, "unfinished": NEUTRAL_COLOR}


def default_action_grid(action_dim: int, levels: tuple[float, ...] = (-1.0, 0.0, 1.0)) -> np.ndarray:
    """All combinations of ``levels`` per dimension, shape (len(levels) ** action_dim, action_dim)."""
    return np.array(list(itertools.product(levels, repeat=action_dim)), dtype=np.float32)


@dataclass(frozen=True)
class EnvSpec:
    """Facts about one supported Gymnasium environment.

    ``action_names`` name the discrete actions, or the points of ``action_grid`` for continuous
    actions, in the order the metrics and counterfactuals use them.
    """

    id: str
    action_kind: str  # "discrete" or "continuous"
    action_names: tuple[str, ...]
    max_episode_steps: int
    success_threshold: float | None  # a return at or above it is a success
    shorter_is_better: bool  # Acrobot: reaching the goal sooner is better
    state_route: str  # the fastest exact-state route that works, see xrl_core.replay
    outcome: OutcomeFn = field(repr=False, compare=False)
    action_grid: np.ndarray | None = field(default=None, repr=False, compare=False)
    description: str = ""
    make_kwargs: dict = field(default_factory=dict, repr=False, compare=False)
    # What counts as a success: "return_at_least" (success_threshold), "terminated" (reaching the
    # goal ends the episode, as in Acrobot) or "truncated" (surviving to the time limit, as in CartPole).
    success_rule: str = ""
    story: str = ""  # the task in plain words, for the guided demo and the offline report
    paper_table: str | None = None  # the env id of the paper's table this env is read against
    # Rendering (xrl_core.render.frames): how to advance past an unwanted frame (a name in
    # frames.SKIP_FRAME_HOOKS; None: render it, always correct) and the attribute of the unwrapped
    # env that render() draws on, which can be grabbed without rgb_array's copy (None: use render()).
    skip_frame: str | None = None
    drawn_surface: str | None = None
    outcome_colors: dict = field(default_factory=dict, repr=False, compare=False)  # outcome -> RGB of its badge
    train_hyperparams: dict = field(default_factory=dict, repr=False, compare=False)  # preset -> PPO settings
    # What an env action does, as a comparable value, where distinct actions can act the same (the
    # continuous lander: a main throttle of -1 or 0 both leave the engine off). None: an action is its index.
    action_effect: Callable | None = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        rule = self.success_rule or ("return_at_least" if self.success_threshold is not None else "terminated")
        if rule not in SUCCESS_RULES:
            raise ValueError(f"env {self.id}: success_rule {rule!r} is not one of {', '.join(SUCCESS_RULES)}")
        if rule == "return_at_least" and self.success_threshold is None:
            raise ValueError(f"env {self.id}: success_rule 'return_at_least' needs a success_threshold")
        object.__setattr__(self, "success_rule", rule)

    @property
    def n_actions(self) -> int:
        """K: the number of discrete actions, or of grid points for continuous actions."""
        return len(self.action_names)

    @property
    def is_continuous(self) -> bool:
        return self.action_kind == "continuous"

    def is_success(self, episode_return: float, terminated: bool) -> bool:
        if self.success_rule == "return_at_least":
            return bool(episode_return >= self.success_threshold)
        if self.success_rule == "truncated":
            return not bool(terminated)  # survived: the episode ended by the time limit, not by failing
        return bool(terminated)

    def outcome_color(self, outcome: str) -> tuple[int, int, int]:
        return tuple(self.outcome_colors.get(outcome, DEFAULT_OUTCOME_COLORS.get(outcome, NEUTRAL_COLOR)))

    def same_effect(self, a, b) -> bool:
        """Whether two env actions make the env do the same thing (see ``action_effect``)."""
        if self.action_effect is None:
            return self.grid_index(a) == self.grid_index(b)
        return self.action_effect(np.asarray(a, np.float64)) == self.action_effect(np.asarray(b, np.float64))

    def grid_index(self, action) -> int:
        """Index of the action in the env's action set, or of the grid point nearest it."""
        if not self.is_continuous:
            return int(action)
        a = np.asarray(action, dtype=np.float64).reshape(1, -1)
        dist = np.linalg.norm(self.action_grid.astype(np.float64) - a, axis=1)
        return int(np.argmin(dist))

    def env_action(self, index: int):
        """The action the env takes for action-set or grid index ``index``."""
        if not self.is_continuous:
            return int(index)
        return self.action_grid[int(index)].copy()

    def to_dict(self) -> dict:
        d = {
            "id": self.id,
            "success_rule": self.success_rule,
            "action_kind": self.action_kind,
            "n_actions": self.n_actions,
            "action_names": list(self.action_names),
            "max_episode_steps": self.max_episode_steps,
            "success_threshold": self.success_threshold,
            "shorter_is_better": self.shorter_is_better,
            "state_route": self.state_route,
            "description": self.description,
        }
        if self.action_grid is not None:
            d["action_grid"] = self.action_grid.tolist()
        return d


ENVS: Registry[EnvSpec] = Registry("environment id")


def register_env(spec: EnvSpec) -> EnvSpec:
    return ENVS.register(spec.id, spec)


def get_env_spec(env_id: str) -> EnvSpec:
    """The spec of a supported env; an unknown id raises with the supported ones listed."""
    return ENVS[env_id]


def make_env(env_id: str, render_mode: str | None = None):
    """A fresh Gymnasium env for a supported id (with its standard time limit)."""
    import gymnasium as gym

    spec = get_env_spec(env_id)
    try:
        return gym.make(spec.id, render_mode=render_mode, **spec.make_kwargs)
    except gym.error.DependencyNotInstalled as exc:  # pragma: no cover - depends on the install
        from xrl_core.errors import MissingDependencyError

        raise MissingDependencyError(
            f"{env_id} needs Box2D: pip install 'gymnasium[box2d]' ({exc})"
        ) from exc


def _acrobot_outcome(terminated: bool, truncated: bool, last_reward: float) -> str:
    if terminated:
        return "goal reached"
    return "time limit" if truncated else "running"


def _lander_outcome(terminated: bool, truncated: bool, last_reward: float) -> str:
    if terminated:
        # LunarLander gives +100 on coming to rest and -100 on a crash or leaving the screen.
        return "landed" if last_reward > 0 else "crashed"
    return "time limit" if truncated else "running"


def _continuous_lander_effect(action: np.ndarray) -> tuple:
    """What LunarLanderContinuous does with an action (gymnasium 1.x): the main engine fires only for
    main > 0, at throttle (clip(main, 0, 1) + 1) / 2; a side booster only for |lateral| > 0.5, at
    clip(|lateral|, 0.5, 1), on the side of its sign."""
    main, lateral = float(np.clip(action[0], -1, 1)), float(np.clip(action[1], -1, 1))
    main_throttle = round((min(main, 1.0) + 1) / 2, 6) if main > 0 else 0.0
    side = 0 if abs(lateral) <= 0.5 else (1 if lateral > 0 else -1)
    return main_throttle, side, round(abs(lateral), 6) if side else 0.0


def _continuous_lander_names(grid: np.ndarray) -> tuple[str, ...]:
    names = []
    for main, lateral in grid:
        # The main engine fires only for main > 0; a lateral booster only for |lateral| > 0.5.
        main_txt = "main engine full" if main > 0 else "main engine off"
        if lateral < -0.5:
            side_txt = "left booster"
        elif lateral > 0.5:
            side_txt = "right booster"
        else:
            side_txt = "no booster"
        names.append(f"{main_txt}, {side_txt} [{main:+.0f},{lateral:+.0f}]")
    return tuple(names)


_LANDER_COLORS = {"landed": GOOD, "crashed": BAD}
# The RL Baselines3 Zoo's tuned PPO for the landers (xrl_core.training, preset "zoo").
_ZOO_LANDER = dict(n_envs=16, n_steps=1024, batch_size=64, gamma=0.999, gae_lambda=0.98, n_epochs=4,
                   learning_rate=3e-4, ent_coef=0.01)

register_env(
    EnvSpec(
        id="Acrobot-v1",
        action_kind="discrete",
        action_names=("torque -1", "no torque", "torque +1"),
        max_episode_steps=500,
        success_threshold=None,
        shorter_is_better=True,
        state_route="acrobot_state",
        outcome=_acrobot_outcome,
        description="Swing the tip of a two-link pendulum above the bar; -1 per step.",
        success_rule="terminated",
        story=("a two-link arm hangs from a bar; by pushing at the elbow the agent must swing the tip above "
               "the line. Every step costs one point, so a shorter episode is a better one."),
        paper_table="Acrobot-v1",
        skip_frame="nothing",  # its frame is a pure function of the state
        drawn_surface="screen",
        outcome_colors={"goal reached": GOOD},
        # Zoo's Acrobot settings without its observation normalization (xrl agents take raw observations).
        train_hyperparams={"zoo": dict(n_envs=16, n_steps=256, batch_size=64, gamma=0.99, gae_lambda=0.94, n_epochs=4,
                                       learning_rate=3e-4, ent_coef=0.0)},
    )
)
register_env(
    EnvSpec(
        id="LunarLander-v3",
        action_kind="discrete",
        action_names=("do nothing", "fire left engine", "fire main engine", "fire right engine"),
        max_episode_steps=1000,
        success_threshold=200.0,
        shorter_is_better=False,
        state_route="replay",
        outcome=_lander_outcome,
        description="Land between the flags; solved at a return of 200.",
        story=("a small spacecraft must land gently on the pad between the two flags. It earns points for "
               "moving towards the pad and slowing down, +100 for coming to rest and -100 for crashing; "
               "firing engines costs a little. A score of 200 or more counts as a successful landing."),
        # The paper names LunarLander-v2 (Gym); v3 is the same task in Gymnasium 1.x.
        paper_table="LunarLander-v2",
        skip_frame="fade_particles",
        drawn_surface="surf",
        outcome_colors=_LANDER_COLORS,
        train_hyperparams={"zoo": _ZOO_LANDER},
    )
)
_LLC_GRID = default_action_grid(2)
register_env(
    EnvSpec(
        id="LunarLanderContinuous-v3",
        action_kind="continuous",
        action_names=_continuous_lander_names(_LLC_GRID),
        max_episode_steps=1000,
        success_threshold=200.0,
        shorter_is_better=False,
        state_route="replay",
        outcome=_lander_outcome,
        action_grid=_LLC_GRID,
        action_effect=_continuous_lander_effect,
        description="LunarLander with throttles in [-1, 1]; actions read through a 3x3 grid.",
        story=("a small spacecraft must land gently between the two flags, steering with two throttles. Coming "
               "to rest earns +100, crashing costs 100; 200 points or more is a successful landing."),
        # The paper's LunarLander agents used continuous actions (METHOD.md).
        paper_table="LunarLander-v2",
        skip_frame="fade_particles",
        drawn_surface="surf",
        outcome_colors=_LANDER_COLORS,
        train_hyperparams={"zoo": _ZOO_LANDER},
    )
)
