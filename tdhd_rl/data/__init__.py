"""Demonstration data: ALOHA-compatible HDF5 episodes."""
from tdhd_rl.data.hdf5 import (
    FORMAT,
    CorruptEpisodeError,
    episode_from_rollout,
    episode_observation,
    is_complete,
    read_episode,
    write_episode,
)

__all__ = ["FORMAT", "CorruptEpisodeError", "episode_from_rollout", "episode_observation", "is_complete", "read_episode", "write_episode"]
