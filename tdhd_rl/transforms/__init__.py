"""Execution-horizon strategies and the chunk executor, as TorchRL transforms.

>>> from tdhd_rl.transforms import TDHDTransform, FixedHorizon, ChunkExecutor, select_horizon, execution_stack
>>> from tdhd_rl.transforms import AgreementGate, DenoisingSpreadGate, TemporalEnsemble, RealTimeChunking
"""
from tdhd_rl.transforms.agreement import AgreementGate, sample_spread
from tdhd_rl.transforms.chunk_executor import LATENCIES, ChunkExecutor
from tdhd_rl.transforms.denoising_spread import DenoisingSpreadGate, denoising_spread
from tdhd_rl.transforms.execution_stack import batched_execution_env, checkpoint_chunk_policy, configure_policy, execution_stack, gated_policy
from tdhd_rl.transforms.fixed_horizon import FixedHorizon
from tdhd_rl.transforms.horizon_rule import (
    calibrate_thresholds,
    select_horizon,
    trajectory_divergence,
    validate_rule_parameters,
)
from tdhd_rl.transforms.jaw_hold import JawClosureHold, hold_closures
from tdhd_rl.transforms.rtc import SCHEDULES, RealTimeChunking, rtc_prefix_weights
from tdhd_rl.transforms.strategy import HorizonStrategy, samples_divergence
from tdhd_rl.transforms.tdhd import TDHDTransform
from tdhd_rl.transforms.temporal_ensemble import TemporalEnsemble
from tdhd_rl.transforms.threshold_gate import ThresholdGate
from tdhd_rl.transforms.unnormalize import UnnormalizeChunk
from tdhd_rl.transforms.video import MultiViewVideo, tile_views

__all__ = [
    "AgreementGate",
    "LATENCIES",
    "RealTimeChunking",
    "SCHEDULES",
    "ChunkExecutor",
    "DenoisingSpreadGate",
    "FixedHorizon",
    "HorizonStrategy",
    "JawClosureHold",
    "MultiViewVideo",
    "TDHDTransform",
    "TemporalEnsemble",
    "ThresholdGate",
    "UnnormalizeChunk",
    "batched_execution_env",
    "calibrate_thresholds",
    "checkpoint_chunk_policy",
    "configure_policy",
    "denoising_spread",
    "execution_stack",
    "gated_policy",
    "hold_closures",
    "rtc_prefix_weights",
    "sample_spread",
    "samples_divergence",
    "select_horizon",
    "tile_views",
    "trajectory_divergence",
    "validate_rule_parameters",
]
