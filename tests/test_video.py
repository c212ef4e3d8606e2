"""The multi-view episode recorder: every control step rendered, one GIF per recorded episode."""
import numpy as np
import pytest
import torch
from torchrl.envs import Compose, TransformedEnv

from tdhd_rl.envs import make_env, make_expert
from tdhd_rl.transforms import ChunkExecutor, MultiViewVideo, tile_views


def test_tile_views_layout_and_errors():
    views = [np.full((4, 5, 3), v, np.uint8) for v in (10, 20, 30)]
    frame = tile_views(views, scale=2)
    assert frame.shape == (8 + 4, 3 * 10 + 4 * 2, 3)
    assert (frame[2:10, 2:12] == 10).all() and (frame[2:10, 14:24] == 20).all() and (frame[:, 12:14] == 255).all()
    assert tile_views(views, caption="t=0").shape[0] == 12 + 4 + 4
    with pytest.raises(ValueError, match="share a height"):
        tile_views([np.zeros((4, 5, 3), np.uint8), np.zeros((3, 5, 3), np.uint8)])
    with pytest.raises(ValueError, match="every must be >= 1, got 0"):
        MultiViewVideo("x", every=0)


def test_records_first_episodes_with_a_render_every_step(tmp_path):
    import imageio.v3 as iio

    base = make_env("needle_reach", seed=0, privileged=True, image_size=(16, 16), max_steps=12)
    recorder = MultiViewVideo(tmp_path, episodes=1, every=1, scale=1)
    env = TransformedEnv(base, recorder)
    expert = make_expert(base)
    env.rollout(12, expert)
    env.rollout(12, expert)  # a second episode: not recorded
    assert recorder.written == [tmp_path / "episode0.gif"]
    frames = iio.imread(tmp_path / "episode0.gif")
    assert frames.shape[0] == 13  # the reset frame + 12 steps
    assert frames.std(axis=0).max() > 0  # the views move


def test_forces_renders_under_the_chunk_executor(tmp_path):
    def run(record):
        base = make_env("needle_reach", seed=0, image_size=(16, 16), max_steps=40)
        recorder = MultiViewVideo(tmp_path / str(record), episodes=int(record), every=1, scale=1)
        env = TransformedEnv(base, Compose(recorder, ChunkExecutor(horizon=10)))  # the recorder under the executor
        td = env.reset()
        chunk = base.action_spec.zero().expand(10, 14).clone()
        chunk[:, :3] = torch.tensor([-0.05, 0.0, 0.12])  # hover the left TCP
        chunk[:, 7:10] = torch.tensor([0.05, 0.0, 0.12])
        td["vla_action", "chunk"] = chunk
        td["vla_action", "exec_len"] = torch.tensor(10)
        env.step(td)
        return base.render_count
    assert run(False) == 2  # reset + the last executed step
    assert run(True) == 11  # reset + every step
