"""The flow-matching VLA policy as TensorDict modules.

>>> from tdhd_rl.modules import make_policy
>>> from tdhd_rl.language import InstructionTokenizer
>>> tokenizer = InstructionTokenizer(["move the left instrument to the needle midpoint"])
>>> policy = make_policy({"variant": "pi05", "num_samples": 2}, tokenizer=tokenizer, seed=0)   # doctest: +SKIP
>>> td = policy(env.reset())                    # ("vla_action", "samples") [K, H, A]  # doctest: +SKIP
"""
from tdhd_rl.modules.action_expert import ActionExpert
from tdhd_rl.modules.compiled import compiled
from tdhd_rl.modules.config import PolicyConfig
from tdhd_rl.modules.normalization import ActionFrame, Normalizer, compute_stats
from tdhd_rl.modules.policy import FlowMatchingLoss, FlowMatchingPolicy, checkpoint_config, load_policy, make_loss, make_policy, save_policy
from tdhd_rl.modules.prefix_encoder import PrefixEncoder
from tdhd_rl.modules.sampler import FlowMatchingSampler, euler_integrate

__all__ = [
    "ActionExpert",
    "ActionFrame",
    "FlowMatchingLoss",
    "FlowMatchingPolicy",
    "FlowMatchingSampler",
    "Normalizer",
    "PolicyConfig",
    "PrefixEncoder",
    "checkpoint_config",
    "compiled",
    "compute_stats",
    "euler_integrate",
    "load_policy",
    "make_loss",
    "make_policy",
    "save_policy",
]
