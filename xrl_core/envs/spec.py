"""The environment registry: every fact the rest of the project needs about a supported env.

Adding an environment is one :func:`register_env` call with an :class:`EnvSpec`: its actions, time
limit, success rule, exact-state route, the words the guided demo uses for it, the paper table it
is read against, its render hooks, the colours of its outcomes and its training presets all live
there, and every other module reads them from it (docs/EXTENDING.md).
"""

from __future__ import annotations

import difflib
import importlib
import itertools
import logging
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import gymnasium as gym
import numpy as np

from xrl_core.envs.state_routes import probe_routes
from xrl_core.foundations.errors import (
    MissingDependencyError,
    UnknownNameError,
    UnsupportedEnvError,
    UnsupportedSpaceError,
    XRLError,
)
from xrl_core.foundations.lazy import lazy_import
from xrl_core.foundations.plugins import PluginError
from xrl_core.foundations.registry import Registry

# Offscreen rendering: pygame must pick the dummy video driver before it is first imported.
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
# MuJoCo's default backend (glfw) needs a display; EGL (Mesa's, or a GPU's) renders rgb_array offscreen.
# It must be chosen before mujoco is first imported. On macOS and Windows MuJoCo picks its own.
if sys.platform.startswith("linux"):
    os.environ.setdefault("MUJOCO_GL", "egl")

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
    state_route: str  # the fastest exact-state route that works, see xrl_core.envs.state_routes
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
    # A continuous action in words (the continuous lander: "main engine 67%, no booster"), for a recorded
    # action that acts unlike its nearest grid point. None: its values.
    describe_action: Callable | None = field(default=None, repr=False, compare=False)
    # True for a spec derived from Gymnasium's registry by get_env_spec (no register_env call).
    derived: bool = False
    observation_dim: int | None = None  # the length of the flat Box observation (derived specs; None: not declared)
    # False when two replays of one seed and one action sequence gave different observations
    # (found by the derivation's probe): branches and rendering cannot restore its states.
    replay_exact: bool = True

    def __post_init__(self) -> None:
        rule = self.success_rule or ("return_at_least" if self.success_threshold is not None else "terminated")
        if rule not in SUCCESS_RULES:
            raise ValueError(f"env {self.id}: success_rule {rule!r} is not one of {', '.join(SUCCESS_RULES)}")
        if rule == "return_at_least" and self.success_threshold is None:
            raise ValueError(f"env {self.id}: success_rule 'return_at_least' needs a success_threshold")
        object.__setattr__(self, "success_rule", rule)

    def make(self, render_mode: str | None = None, checked: bool = True):
        """A fresh Gymnasium env of this spec (with its standard time limit); see :func:`make_env`."""
        if self.id in gym.registry:
            _route_mujoco_warnings(gym.registry[self.id].entry_point)
        try:
            return gym.make(self.id, render_mode=render_mode, disable_env_checker=not checked, **self.make_kwargs)
        except gym.error.DependencyNotInstalled as exc:
            raise _missing_dependency(self.id, exc) from None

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

    def taken_action_name(self, action) -> str:
        """The name of an action as it was taken. Discrete: its name. Continuous: its nearest grid point's
        name where that point acts the same; otherwise what it did and its values (a main throttle of 0.34
        fires the lander's engine at 67%, though the nearest grid point [+0,+0] leaves it off)."""
        index = self.grid_index(action)
        if not self.is_continuous or self.same_effect(action, self.env_action(index)):
            return self.action_names[index]
        a = np.asarray(action, np.float64).ravel()
        values = "[" + ",".join(f"{v:+.2f}" for v in a) + "]"
        if self.describe_action is None:
            return f"{values} (nearest grid point {self.action_names[index]})"
        return f"{self.describe_action(a)} {values}"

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
            "derived": self.derived,
            "observation_dim": self.observation_dim,
            "replay_exact": self.replay_exact,
        }
        if self.action_grid is not None:
            d["action_grid"] = self.action_grid.tolist()
        return d


ENVS: Registry[EnvSpec] = Registry("environment id")
_DERIVED: dict[str, EnvSpec] = {}  # specs derived in this process, by id


def register_env(spec: EnvSpec) -> EnvSpec:
    _DERIVED.pop(spec.id, None)  # a registered spec replaces one derived earlier in this process
    return ENVS.register(spec.id, spec)


def get_env_spec(env_id: str) -> EnvSpec:
    """The spec of an env: the registered one, else one derived from Gymnasium's registry (cached).

    An id neither holds raises with the registered ids listed; an id whose spaces xrl cannot
    handle raises :class:`UnsupportedSpaceError` naming the space (see :func:`derive_env_spec`).
    """
    if env_id in ENVS:
        return ENVS[env_id]
    spec = _DERIVED.get(env_id)
    if spec is None:
        spec = derive_env_spec(env_id)
    return spec


def _route_mujoco_warnings(entry_point) -> None:
    """MuJoCo writes its warnings (a deprecated attribute in Gymnasium's own models) to MUJOCO_LOG.TXT
    in the working directory; send them to Python's logging instead, once."""
    global _MUJOCO_WARNINGS_ROUTED
    if _MUJOCO_WARNINGS_ROUTED or "mujoco" not in str(entry_point):
        return
    try:
        mujoco = lazy_import("mujoco")

        mujoco.set_mju_user_warning(logging.getLogger("xrl.mujoco").info)
    except Exception:  # noqa: BLE001, S110 - MuJoCo missing or without the hook: its default handler stays
        pass
    _MUJOCO_WARNINGS_ROUTED = True


_MUJOCO_WARNINGS_ROUTED = False


def make_env(env_id: str, render_mode: str | None = None, checked: bool = True):
    """A fresh Gymnasium env for a supported id (with its standard time limit).

    ``checked=False`` leaves out Gymnasium's passive env checker (it only warns, on the first reset
    and step, about spaces and return types): the rollout engine restores an env per branch, from
    an env that was checked when its episode was recorded, and the check cost 0.2 ms a branch.
    """
    return get_env_spec(env_id).make(render_mode=render_mode, checked=checked)


def _missing_dependency(env_id: str, exc: Exception):
    text = str(exc).lower()
    if "mujoco" in text:
        return MissingDependencyError(f"{env_id} needs MuJoCo: pip install 'xrl[mujoco]' ({exc})")
    if "box2d" in text:
        return MissingDependencyError(f"{env_id} needs Box2D: pip install 'gymnasium[box2d]' ({exc})")
    return MissingDependencyError(f"{env_id} needs a package that is not installed: {exc}")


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


def _continuous_lander_describe(action: np.ndarray) -> str:
    """What a continuous lander action does, in words: "main engine 67%, left booster 80%"."""
    main_throttle, side, side_throttle = _continuous_lander_effect(action)
    main_txt = f"main engine {main_throttle:.0%}" if main_throttle else "main engine off"
    side_txt = "no booster" if not side else f"{'right' if side > 0 else 'left'} booster {side_throttle:.0%}"
    return f"{main_txt}, {side_txt}"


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
# The RL Baselines3 Zoo's tuned PPO for the landers (xrl_core.training.presets, preset "zoo").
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
        describe_action=_continuous_lander_describe,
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


# -- Derived specs: any env Gymnasium knows, with no code --------------------------------------
#
# get_env_spec derives a spec for an id Gymnasium registers and register_env does not: actions and
# observation size from its spaces, the time limit and success threshold from gym.spec(id), and
# the outcome words from OUTCOMES below where xrl knows the env family (else "terminated" /
# "time limit"). The exact-state route and whether seed + action replay is exact at all are found
# by a short probe (xrl_core.envs.state_routes.probe_routes). docs/ENVS.md lists what works where.

ENV_MODULES_VAR = "XRL_ENV_MODULES"
# Continuous actions are read through a grid of low / middle / high per dimension: the full product
# up to this many dimensions (3**4 = 81 points, BipedalWalker); above it, the centre plus each
# dimension alone at its low and its high (2 * dims + 1 points: 35 for Humanoid's 17), since every
# metric and counterfactual costs one evaluation per grid point.
MAX_FULL_GRID_DIMS = 4
# The ids `xrl envs` derives when none are named: the ones docs/ENVS.md reports as tested.
DOCUMENTED_IDS = ("CartPole-v1", "MountainCar-v0", "MountainCarContinuous-v0", "Pendulum-v1", "BipedalWalker-v3",
                  "InvertedPendulum-v5")


@dataclass(frozen=True)
class OutcomeDeclaration:
    """What xrl knows about an env family that Gymnasium's registry does not say.

    ``terminated`` is the outcome of an episode the env ended itself: a word, or a function of the
    last reward (BipedalWalker's -100 marks a fall). ``success_rule`` None means: ``return_at_least``
    where a threshold exists (``success_threshold`` here, else Gymnasium's ``reward_threshold``),
    else ``terminated``.
    """

    terminated: str | Callable[[float], str] = "terminated"
    truncated: str = "time limit"
    success_rule: str | None = None
    success_threshold: float | None = None  # xrl's own, where Gymnasium declares none
    shorter_is_better: bool = False
    good: tuple[str, ...] = ()
    bad: tuple[str, ...] = ()
    story: str = ""
    action_names: tuple[str, ...] = ()  # what each discrete action does, from the env's documentation


def _walker_ending(last_reward: float) -> str:
    # BipedalWalker sets the reward to exactly -100 when the hull touches the ground or it walks off the
    # left edge; otherwise a terminated episode reached the far end of the terrain.
    return "fell" if last_reward == -100 else "reached the end"


_BALANCE = {"terminated": "fell", "truncated": "balanced", "success_rule": "truncated", "good": ("balanced",),
            "bad": ("fell",)}
_WALKER = {"terminated": _walker_ending, "good": ("reached the end",), "bad": ("fell",),
           "story": ("a two-legged robot must walk to the end of a rough terrain. It earns points for moving forward,"
                     " pays a little for motor torque and loses 100 if it falls; 300 points is a successful walk.")}
_UPRIGHT = {"terminated": "fell", "bad": ("fell",)}
# By Gymnasium's env name (the id without version). A few lines each; anything else gets the defaults.
OUTCOMES: dict[str, OutcomeDeclaration] = {
    "CartPole": OutcomeDeclaration(**_BALANCE, story=(
        "a cart must keep a pole upright by pushing left or right. The episode ends when the pole falls past"
        " 12 degrees or the cart leaves the track; surviving to the time limit is a success."),
        action_names=("push left", "push right")),
    "MountainCar": OutcomeDeclaration(
        "goal reached", success_rule="terminated", shorter_is_better=True, good=("goal reached",), story=(
            "an underpowered car in a valley must rock back and forth to reach the flag on the right hill."
            " Every step costs one point, so reaching the flag sooner is better."),
        action_names=("accelerate left", "no acceleration", "accelerate right")),
    "MountainCarContinuous": OutcomeDeclaration(
        "goal reached", success_rule="terminated", good=("goal reached",), story=(
        "an underpowered car in a valley must rock back and forth to reach the flag on the right hill, with a"
        " throttle in [-1, 1]. Reaching the flag earns 100 points; every push costs a little fuel.")),
    # Pendulum never terminates and Gymnasium declares no threshold: -200 over its 200 steps is xrl's own
    # line, an average cost under 1 per step, which only a pendulum kept mostly upright achieves.
    "Pendulum": OutcomeDeclaration(success_rule="return_at_least", success_threshold=-200.0, good=(), story=(
        "a pendulum hangs from a pivot; by applying torque the agent must swing it up and keep it upright."
        " Every step costs by how far it is from upright, how fast it spins and how hard it pushes.")),
    "BipedalWalker": OutcomeDeclaration(**_WALKER),
    "BipedalWalkerHardcore": OutcomeDeclaration(**_WALKER),
    "InvertedPendulum": OutcomeDeclaration(**_BALANCE, story=(
        "a cart on a rail must keep a pole upright by pushing it; the episode ends when the pole tilts too far,"
        " and surviving to the time limit is a success.")),
    "InvertedDoublePendulum": OutcomeDeclaration(**_BALANCE, story=(
        "a cart must keep a two-link pole upright; the episode ends when the tip drops too low.")),
    "Hopper": OutcomeDeclaration(**_UPRIGHT),
    "Ant": OutcomeDeclaration(**_UPRIGHT),
    "Walker2d": OutcomeDeclaration(**_UPRIGHT, success_rule="truncated"),
    "Humanoid": OutcomeDeclaration(**_UPRIGHT, success_rule="truncated"),
}


@dataclass(frozen=True)
class _DeclaredOutcome:
    """A spec's outcome function read off its declaration (an object, so a spec stays picklable)."""

    declaration: OutcomeDeclaration

    def __call__(self, terminated: bool, truncated: bool, last_reward: float) -> str:
        if terminated:
            word = self.declaration.terminated
            return word(last_reward) if callable(word) else word
        return self.declaration.truncated if truncated else "running"


def _format_number(value: float) -> str:
    text = f"{float(value):.4g}"
    return text if any(c in text for c in ".eni") else text + ".0"


def box_action_grid(low, high) -> np.ndarray:
    """The grid a Box action space is read through: low, middle and high of every dimension.

    Unbounded dimensions use -1 / 0 / 1. Up to ``MAX_FULL_GRID_DIMS`` dimensions every combination
    (3 ** dims points); beyond, the centre and each dimension alone at its low and its high.
    """
    low = np.asarray(low, np.float64).reshape(-1)
    high = np.asarray(high, np.float64).reshape(-1)
    low = np.where(np.isfinite(low), low, -1.0)
    high = np.where(np.isfinite(high), high, 1.0)
    mid = (low + high) / 2
    dims = len(low)
    if dims <= MAX_FULL_GRID_DIMS:
        rows = list(itertools.product(*[(lo, mi, hi) for lo, mi, hi in zip(low, mid, high)]))
    else:
        rows = [tuple(mid)]
        for i in range(dims):
            for end in (low, high):
                row = mid.copy()
                row[i] = end[i]
                rows.append(tuple(row))
    return np.array(rows, dtype=np.float32)


def grid_point_names(grid: np.ndarray) -> tuple[str, ...]:
    return tuple("[" + ", ".join(_format_number(v) for v in row) + "]" for row in grid)


def _space_text(space) -> str:
    text = str(space)
    return text if len(text) <= 120 else text[:117] + "..."


def _check_spaces(env_id: str, obs_space, act_space) -> None:
    supported = "xrl handles flat Box observations (one dimension) with Discrete or one-dimensional Box actions"
    if not (isinstance(obs_space, gym.spaces.Box) and len(obs_space.shape) == 1):
        raise UnsupportedSpaceError(f"{env_id} observes {_space_text(obs_space)}; {supported}"
                                    " (wrap it, e.g. with gymnasium.wrappers.FlattenObservation, and register that)")
    if isinstance(act_space, gym.spaces.Discrete):
        if int(act_space.start) != 0:
            raise UnsupportedSpaceError(f"{env_id} acts in {_space_text(act_space)}, whose actions start at"
                                        f" {int(act_space.start)}; {supported}, numbered from 0")
        return
    if not (isinstance(act_space, gym.spaces.Box) and len(act_space.shape) == 1):
        raise UnsupportedSpaceError(f"{env_id} acts in {_space_text(act_space)}; {supported}")


def _unknown_message(env_id: str) -> str:
    known = list(ENVS.names()) + [i for i in gym.registry if i not in ENVS]
    close = difflib.get_close_matches(str(env_id), known, n=1)
    hint = f" Did you mean {close[0]!r}?" if close else ""
    return (f"unknown environment id {env_id!r}.{hint} Registered: {', '.join(ENVS.names())}; derived: any of the"
            f" {len(gym.registry)} ids the installed Gymnasium knows (`xrl envs --all`), e.g."
            f" {', '.join(DOCUMENTED_IDS)}. A custom env: --env-module MODULE (the module that registers it)")


def derive_env_spec(env_id: str) -> EnvSpec:
    """A spec for an id Gymnasium registers, read off its spaces and ``gym.spec(id)`` (cached).

    Refused with one line: an id Gymnasium does not know, an id that names a module (``mod:Env-v0``:
    importing is an opt-in, ``--env-module``), an env without a time limit, unsupported spaces.
    """
    if not isinstance(env_id, str) or not env_id:
        raise UnknownNameError(f"environment id {env_id!r} is not a name; see `xrl envs`")
    if ":" in env_id:
        raise UnknownNameError(f"environment id {env_id!r} names a module to import; xrl imports env modules only"
                               " when asked: pass --env-module MODULE and the id without the module part")
    load_env_modules()
    try:
        gspec = gym.spec(env_id)
    except gym.error.Error:
        raise UnknownNameError(_unknown_message(env_id)) from None
    _route_mujoco_warnings(gspec.entry_point)
    try:
        env = gym.make(env_id)
    except gym.error.DependencyNotInstalled as exc:
        raise _missing_dependency(env_id, exc) from None
    except Exception as exc:  # noqa: BLE001 - any failure of the env's own constructor is one line
        raise UnsupportedEnvError(f"gym.make({env_id!r}) failed ({type(exc).__name__}: {str(exc)[:200]})") from None
    try:
        obs_space, act_space = env.observation_space, env.action_space
    finally:
        env.close()
    if not gspec.max_episode_steps:
        raise UnsupportedEnvError(f"{env_id} has no time limit (max_episode_steps); xrl runs branches to the env's own"
                                  " limit: register it with gymnasium.register(..., max_episode_steps=N)")
    _check_spaces(env_id, obs_space, act_space)
    decl = OUTCOMES.get(gspec.name if gspec.namespace is None else "", OutcomeDeclaration())
    threshold = decl.success_threshold if decl.success_threshold is not None else gspec.reward_threshold
    rule = decl.success_rule or ("return_at_least" if threshold is not None else "terminated")
    continuous = isinstance(act_space, gym.spaces.Box)
    grid = box_action_grid(act_space.low, act_space.high) if continuous else None
    if continuous:
        names = grid_point_names(grid)
    elif len(decl.action_names) == int(act_space.n):
        names = tuple(decl.action_names)
    else:
        names = tuple(f"action {i}" for i in range(int(act_space.n)))
    limit = int(gspec.max_episode_steps)
    kind = (f"{len(names)} grid points over {act_space.shape[0]} continuous dimension(s)" if continuous
            else f"{len(names)} discrete actions")
    success = {"return_at_least": f"success at a return of {_format_number(threshold or 0.0)}",
               "terminated": "success: the env ends the episode", "truncated": "success: surviving to the limit"}[rule]
    spec = EnvSpec(
        id=env_id, action_kind="continuous" if continuous else "discrete", action_names=names,
        max_episode_steps=limit, success_threshold=float(threshold) if rule == "return_at_least" else None,
        shorter_is_better=decl.shorter_is_better, state_route="replay", outcome=_DeclaredOutcome(decl),
        action_grid=grid, success_rule=rule,
        description=f"Derived from Gymnasium: {obs_space.shape[0]} observations, {kind}, {success}.",
        story=decl.story or (f"an agent acts in the {gspec.name} environment; an episode ends when the env ends it or"
                             f" after {limit} steps."),
        outcome_colors={**{o: GOOD for o in decl.good}, **{o: BAD for o in decl.bad}}, derived=True,
        observation_dim=int(obs_space.shape[0]), replay_exact=not gspec.nondeterministic,
    )
    if spec.replay_exact:
        try:
            route, exact = probe_routes(spec)  # its envs are made by the spec itself, not through get_env_spec
        except XRLError:
            raise
        except Exception as exc:  # noqa: BLE001 - the env's own code failed while it was stepped with random actions
            raise UnsupportedEnvError(f"{env_id} failed while xrl probed it with seeded random actions"
                                      f" ({type(exc).__name__}: {str(exc)[:200]})") from None
        spec = replace(spec, state_route=route, replay_exact=exact)
    _DERIVED[env_id] = spec
    return spec


def load_env_modules(names=()) -> list[str]:
    """Import the user's env modules, each of which registers its envs with Gymnasium when imported.

    ``names`` (from ``--env-module``) are added to ``XRL_ENV_MODULES``, so the worker processes
    xrl starts import them too. Importing a module runs its code: naming it is the opt-in.
    """
    listed = [n.strip() for n in os.environ.get(ENV_MODULES_VAR, "").split(",") if n.strip()]
    given = [str(n).strip() for n in names]
    if any(not n for n in given):
        raise PluginError("--env-module needs a module name, got an empty one; give the importable name of your"
                          " module, e.g. --env-module my_envs")
    wanted = list(dict.fromkeys(listed + given))
    for name in wanted:
        if name in sys.modules:
            continue
        if not all(part.isidentifier() for part in name.split(".")):
            hint = (f"for the file {name}, put its folder on PYTHONPATH and give --env-module {os.path.splitext(os.path.basename(name))[0]}"
                    if name.endswith(".py") or "/" in name or os.sep in name else "give a dotted module name, e.g. my_envs")
            raise PluginError(f"env module {name!r} (--env-module or {ENV_MODULES_VAR}) is not a module name; {hint}")
        try:
            importlib.import_module(name)
        except ModuleNotFoundError as exc:
            raise PluginError(f"env module {name!r} (--env-module or {ENV_MODULES_VAR}) cannot be imported: {exc};"
                              " install it or put its folder on PYTHONPATH") from None
        except (Exception, SystemExit) as exc:  # noqa: BLE001 - whatever the user's module raises is one line
            what = " ".join(str(exc).split())
            raise PluginError(f"env module {name!r} failed while it was imported ({type(exc).__name__}: {what});"
                              " fix the module, or drop it from --env-module / " + ENV_MODULES_VAR) from None
    # Only once every module imported: a name that failed must not stay behind for the next call (or worker).
    if wanted != listed:
        os.environ[ENV_MODULES_VAR] = ",".join(wanted)
    return wanted


def known_env_ids() -> list[str]:
    """Every id xrl can be given: the registered ones, then every id in Gymnasium's registry."""
    load_env_modules()
    return list(ENVS.names()) + sorted(i for i in gym.registry if i not in ENVS)
