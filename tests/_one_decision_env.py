"""A hand-made env for tests/test_fidelity_power.py: one step of 30 decides the outcome.

A module of its own, registered with Gymnasium on import, so that the processes xrl starts (the tree
engine's walker is a fresh interpreter) know it too, through ``XRL_ENV_MODULES``.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

ENV_ID = "XrlTestOneDecision-v0"
LENGTH = 30


class OneDecision(gym.Env):
    observation_space = gym.spaces.Box(-1.0, 2.0, (3,), np.float32)
    action_space = gym.spaces.Discrete(2)
    metadata = {"render_modes": []}

    def __init__(self, render_mode=None):
        self.render_mode = render_mode

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        self.d = int(self.np_random.integers(0, LENGTH))
        self.w = self.np_random.uniform(0.0, 1.0, LENGTH)
        return self._obs(), {}

    def _obs(self):
        t = min(self.t, LENGTH - 1)
        return np.array([self.t / LENGTH, self.w[t], float(self.t == self.d)], np.float32)

    def step(self, action):
        a = int(action)
        if self.t == self.d:
            reward = 10.0 if a == 1 else -10.0
        else:
            reward = float(self.w[self.t]) if a == 1 else 0.0
        self.t += 1
        return self._obs(), reward, self.t >= LENGTH, False, {}


if ENV_ID not in gym.registry:
    gym.register(ENV_ID, entry_point=OneDecision, max_episode_steps=LENGTH)
