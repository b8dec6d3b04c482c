"""A Hopper whose observations turn to NaN after a set number of steps (per env process), for the NaN guard.
Used as the env id `nan_env:NaNHopper-v0` (gymnasium imports this module, found on PYTHONPATH)."""

import gymnasium as gym
import numpy as np
from gymnasium.envs.mujoco.hopper_v5 import HopperEnv

NAN_AFTER = 300  # steps of each env process: inside the second 400-step epoch of two envs


class NaNHopper(HopperEnv):
    steps = 0

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        NaNHopper.steps += 1
        return (obs * np.nan if NaNHopper.steps > NAN_AFTER else obs), reward, terminated, truncated, info


gym.register("NaNHopper-v0", entry_point=NaNHopper, max_episode_steps=1000)
