"""Fixtures shared by the test files."""
import pytest

from tdhd_rl.testing import tiny_policy_config as _tiny_policy_config


@pytest.fixture(scope="session")
def tiny_policy_config():
    """``tiny_policy_config(**overrides)``: the tiny policy's config
    (:data:`tdhd_rl.testing.TINY_POLICY`, a fresh dict) with ``overrides`` applied. Module-level
    constants import :func:`tdhd_rl.testing.tiny_policy_config` itself."""
    return _tiny_policy_config
