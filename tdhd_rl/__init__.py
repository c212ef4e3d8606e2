"""tdhd_rl: reliable execution of flow-matching VLA policies with Trajectory Divergence Horizon
Decision, as a TorchRL stack."""
from tdhd_rl.transforms import ChunkExecutor, FixedHorizon, TDHDTransform, select_horizon, trajectory_divergence

__version__ = "0.1.0"

__all__ = ["ChunkExecutor", "FixedHorizon", "TDHDTransform", "__version__", "select_horizon", "trajectory_divergence"]
