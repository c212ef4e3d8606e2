"""Execution-horizon strategies and the chunk executor, as TorchRL transforms.

>>> from tdhd_rl.transforms import TDHDTransform, FixedHorizon, ChunkExecutor, select_horizon, execution_stack
"""
from tdhd_rl.transforms.chunk_executor import ChunkExecutor
from tdhd_rl.transforms.execution_stack import execution_stack, gated_policy
from tdhd_rl.transforms.fixed_horizon import FixedHorizon
from tdhd_rl.transforms.horizon_rule import (
    calibrate_thresholds,
    select_horizon,
    trajectory_divergence,
    validate_rule_parameters,
)
from tdhd_rl.transforms.strategy import HorizonStrategy, samples_divergence
from tdhd_rl.transforms.tdhd import TDHDTransform
from tdhd_rl.transforms.unnormalize import UnnormalizeChunk
from tdhd_rl.transforms.video import MultiViewVideo, tile_views

__all__ = [
    "ChunkExecutor",
    "FixedHorizon",
    "HorizonStrategy",
    "MultiViewVideo",
    "TDHDTransform",
    "UnnormalizeChunk",
    "calibrate_thresholds",
    "execution_stack",
    "gated_policy",
    "samples_divergence",
    "select_horizon",
    "tile_views",
    "trajectory_divergence",
    "validate_rule_parameters",
]
