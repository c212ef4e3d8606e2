"""The smallest useful flow-matching policy config, for tests and quick experiments."""
from __future__ import annotations

__all__ = ["TINY_POLICY", "tiny_policy_config"]

#: :class:`~tdhd_rl.modules.PolicyConfig` fields of a policy small enough to build, train and run in
#: seconds (16x16 views, width 32, two layers, H = 8, two Euler steps); the rest keep their defaults.
TINY_POLICY = dict(image_size=(16, 16), stem_channels=(8, 16), width=32, expert_width=32, depth=2, heads=2,
                   head_dim=16, horizon=8, num_steps=2, tokens_per_view=4)


def tiny_policy_config(**overrides) -> dict:
    """A fresh copy of :data:`TINY_POLICY` with ``overrides`` applied.

    Example:
        >>> from tdhd_rl.language import InstructionTokenizer
        >>> from tdhd_rl.modules import make_policy
        >>> policy = make_policy(tiny_policy_config(horizon=12), tokenizer=InstructionTokenizer(["cut"]), seed=0)
        >>> policy.horizon
        12
    """
    return {**TINY_POLICY, **overrides}
