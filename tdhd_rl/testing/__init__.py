"""Test doubles shared by the tests and the docs: a mock dual-arm env and a stand-in policy.

They exercise the execution stack without PyBullet or a trained model; they are not a
substitute for :mod:`tdhd_rl.envs` or :mod:`tdhd_rl.modules`.
"""
from tdhd_rl.testing.chunk_policy import StandInChunkPolicy
from tdhd_rl.testing.mock_env import ACTION_LAYOUT, STATE_LAYOUT, MockDualArmEnv

__all__ = ["ACTION_LAYOUT", "MockDualArmEnv", "STATE_LAYOUT", "StandInChunkPolicy"]
