"""Multi-view episode videos: a transform that records chosen episodes of one env as GIFs."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs.transforms import Transform

from tdhd_rl import keys
from tdhd_rl._io import atomic_path
from tdhd_rl._validation import check_int

__all__ = ["MultiViewVideo", "tile_views"]

_GAP = 2  #: white pixels between views
_BAND = 12  #: height of the caption band above the views


def tile_views(views: list[np.ndarray], scale: int = 1, caption: str | None = None) -> np.ndarray:
    """Views (``H x W x 3`` uint8, same height) side by side, upscaled ``scale`` times (nearest),
    with a white gap between them and, if ``caption`` is given, a caption band above."""
    if not views:
        raise ValueError("tile_views needs at least one view.")
    heights = {v.shape[0] for v in views}
    if len(heights) != 1:
        raise ValueError(f"views must share a height, got {sorted(heights)}.")
    big = [np.repeat(np.repeat(v, scale, axis=0), scale, axis=1) for v in views]
    h = big[0].shape[0]
    width = sum(v.shape[1] for v in big) + _GAP * (len(big) + 1)
    band = _BAND if caption is not None else 0
    frame = np.full((band + h + 2 * _GAP, width, 3), 255, np.uint8)
    x = _GAP
    for v in big:
        frame[band + _GAP: band + _GAP + h, x: x + v.shape[1]] = v
        x += v.shape[1] + _GAP
    if caption is not None:
        from PIL import Image, ImageDraw  # pillow comes with imageio

        image = Image.fromarray(frame)
        ImageDraw.Draw(image).text((_GAP, 0), caption, fill=(0, 0, 0))
        frame = np.asarray(image)
    return frame


class MultiViewVideo(Transform):
    """Record the first ``episodes`` episodes of the env below as multi-view GIFs.

    Put it directly on one (unbatched) :class:`~tdhd_rl.envs.SurgicalEnv`, under the chunk
    executor: it sees every control step. While it records, it sets the env's
    ``"render_observation"`` flag on every step (the chunk executor asks for renders at replans
    only), so every frame is a real camera image; the physics does not depend on rendering. A
    frame tiles the cameras side by side under a caption (step, stage, stage successes so far).
    Each episode is written when it ends, atomically, to ``<out_dir>/<prefix><k>.gif``;
    :attr:`written` lists the files.

    Args:
        out_dir (str or Path): folder of the GIFs (created).

    Keyword Args:
        episodes (int): how many episodes to record, from the first. Defaults to 1.
        every (int): keep every ``every``-th control step. Defaults to 2 (15 fps of a 30 Hz env).
        scale (int): nearest-neighbour upscaling of the views. Defaults to 2.
        prefix (str): file name prefix. Defaults to ``"episode"``.
        cameras (tuple[str, ...]): the views, left to right. Defaults to ``keys.CAMERAS``.
    """

    def __init__(
        self,
        out_dir: str | Path,
        *,
        episodes: int = 1,
        every: int = 2,
        scale: int = 2,
        prefix: str = "episode",
        cameras: tuple[str, ...] = keys.CAMERAS,
    ):
        super().__init__()
        check_int("episodes", episodes, minimum=0)
        check_int("every", every, minimum=1)
        check_int("scale", scale, minimum=1)
        if not cameras:
            raise ValueError("MultiViewVideo needs at least one camera.")
        self.out_dir = Path(out_dir)
        self.episodes, self.every, self.scale, self.prefix = episodes, every, scale, prefix
        self.cameras = tuple(cameras)
        self.written: list[Path] = []
        self._frames: list[np.ndarray] = []
        self._count = 0  # episodes started
        self._t = 0
        self._succeeded: dict[str, bool] = {}
        self._recording = False

    # -- frames ------------------------------------------------------------------------------
    def _grab(self, td: TensorDictBase, force: bool = False) -> None:
        if not (force or self._t % self.every == 0):
            return
        views = [td.get(keys.camera_key(cam)).permute(1, 2, 0).cpu().numpy() for cam in self.cameras]
        success = td.get(keys.SUCCESS, None)
        if success is not None:
            for stage in success.keys():
                self._succeeded[stage] = self._succeeded.get(stage, False) or bool(success[stage].any())
        stage = td.get(keys.STAGE, None)
        caption = f"t={self._t}" + (f"  stage {int(stage)}" if stage is not None else "") + "".join(
            f"  {s}:{'ok' if v else '-'}" for s, v in self._succeeded.items())
        self._frames.append(tile_views(views, self.scale, caption))

    def _write(self) -> None:
        if self._frames:
            import imageio.v3 as iio

            path = self.out_dir / f"{self.prefix}{self._count - 1}.gif"
            with atomic_path(path) as tmp:
                iio.imwrite(tmp, np.stack(self._frames), duration=1000.0 * self.every / 30.0, loop=0)
            self.written.append(path)
        self._frames, self._recording = [], False

    # -- transform hooks ---------------------------------------------------------------------
    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self._recording and keys.RENDER in tensordict.keys():
            tensordict.set(keys.RENDER, torch.ones_like(tensordict.get(keys.RENDER), dtype=torch.bool))
        return tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        if self._recording:  # reset before the episode ended (e.g. a collector's reset): keep it
            self._write()
        if self._count < self.episodes:
            self._count += 1
            self._recording, self._t, self._succeeded = True, 0, {}
            self._grab(tensordict_reset, force=True)
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self._recording:
            self._t += 1
            done = bool(next_tensordict.get(keys.DONE).any())
            self._grab(next_tensordict, force=done)
            if done:
                self._write()
        return next_tensordict
