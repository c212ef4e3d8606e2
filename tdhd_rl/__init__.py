"""tdhd_rl: reliable execution of flow-matching VLA policies with Trajectory Divergence Horizon
Decision, as a TorchRL stack."""
from tdhd_rl.transforms import ChunkExecutor, FixedHorizon, TDHDTransform, select_horizon, trajectory_divergence
from tdhd_rl import config_schema as _config_schema  # noqa: F401 - registers the apps' config schemas with Hydra

__version__ = "0.1.0"

__all__ = ["ChunkExecutor", "FixedHorizon", "TDHDTransform", "__version__", "select_horizon", "trajectory_divergence"]
