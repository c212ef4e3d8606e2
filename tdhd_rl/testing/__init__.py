"""Test doubles shared by the tests and the docs: a mock dual-arm env, a stand-in policy and
the config of a tiny real policy.

They exercise the execution stack without PyBullet or a trained model; they are not a
substitute for :mod:`tdhd_rl.envs` or :mod:`tdhd_rl.modules`.
"""
from tdhd_rl.testing.chunk_policy import StandInChunkPolicy
from tdhd_rl.testing.mock_env import ACTION_LAYOUT, STATE_LAYOUT, MockDualArmEnv
from tdhd_rl.testing.tiny_policy import TINY_POLICY, tiny_policy_config

__all__ = ["ACTION_LAYOUT", "MockDualArmEnv", "STATE_LAYOUT", "StandInChunkPolicy", "TINY_POLICY", "tiny_policy_config"]
