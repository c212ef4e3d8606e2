"""Render one expert episode of a task as a multi-view keyframe grid (PNG) and a GIF.

    python scripts/render_episode.py --task needle --seed 0 --image-size 240 320 \
        --out docs/needle_episode.png --gif docs/needle_episode.gif --frames 6

The PNG has one column per keyframe (evenly spaced over the episode, first and last included)
and three rows (exterior, left wrist, right wrist), with a thin white gap between tiles, the row
names on the left and, above each column, the step index and the stage name. The GIF shows the
three views side by side, every ``--gif-every``-th frame, at ``--fps``. Both files are written
atomically (``tdhd_rl._io.atomic_path``: a temporary file in the same folder, then a rename).

``main(argv)`` is importable (tests call it directly) and returns a summary dict.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

#: white gap between tiles and around the grid [px]
GAP = 2
#: height of the label band above each column [px]
LABEL_H = 14
#: width of the row-name band on the left of the grid [px]
ROW_LABEL_W = 72
ROW_NAMES = ("exterior", "left wrist", "right wrist")


def grid_size(n_frames: int, height: int, width: int, n_rows: int = 3) -> tuple[int, int]:
    """``(width, height)`` in pixels of the keyframe grid for tiles of ``height x width``."""
    grid_w = ROW_LABEL_W + n_frames * width + (n_frames + 1) * GAP
    grid_h = LABEL_H + n_rows * height + (n_rows + 1) * GAP
    return grid_w, grid_h


def keyframe_indices(n_total: int, n_frames: int) -> list[int]:
    """``n_frames`` indices evenly spaced over ``range(n_total)``, first and last included."""
    if n_total < 1:
        raise ValueError("the episode has no frames")
    n = max(1, min(n_frames, n_total))
    if n == 1:
        return [n_total - 1]
    return [int(round(i * (n_total - 1) / (n - 1))) for i in range(n)]


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", default="needle", help="needle_reach, needle_pick, needle_regrasp or needle")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--image-size", type=int, nargs=2, default=(240, 320), metavar=("H", "W"))
    ap.add_argument("--frames", type=int, default=6, help="number of keyframes (columns) in the PNG")
    ap.add_argument("--out", default="docs/needle_episode.png", help="PNG keyframe grid")
    ap.add_argument("--gif", default=None, help="GIF of the whole episode (omit to skip)")
    ap.add_argument("--gif-every", type=int, default=2, help="keep every n-th frame in the GIF")
    ap.add_argument("--gif-scale", type=float, default=1.0, help="resize GIF frames by this factor")
    ap.add_argument("--fps", type=float, default=15.0)
    ap.add_argument("--max-steps", type=int, default=None, help="override the task's time limit")
    return ap.parse_args(argv)


def run_episode(task: str, seed: int, image_size, max_steps=None):
    """One expert episode with every step rendered: ``(frames, stages, outcome)``.

    ``frames`` is a list (reset observation first, then one per step) of dicts with ``step``,
    ``stage`` (name) and ``views`` (three ``H x W x 3`` uint8 arrays in ``ROW_NAMES`` order).
    """
    import torch

    from tdhd_rl import keys
    from tdhd_rl.envs import make_env, make_expert

    env = make_env(task, privileged=True, seed=seed, image_size=tuple(image_size), max_steps=max_steps)
    try:
        steps = env.max_steps
        td = env.rollout(steps, make_expert(env))
        stages = list(env.stages)
    finally:
        env.close()
    n = td.shape[0]

    def views(obs, i):
        return [obs.get(keys.camera_key(cam)[1:])[i].permute(1, 2, 0).numpy() for cam in keys.CAMERAS]

    obs0 = td.get(keys.OBSERVATION)
    obs1 = td.get(("next", keys.OBSERVATION))
    frames = [{"step": 0, "stage": stages[int(obs0.get("stage")[0])], "views": views(obs0, 0)}]
    for i in range(n):
        frames.append({"step": i + 1, "stage": stages[int(obs1.get("stage")[i])], "views": views(obs1, i)})

    success = td.get(("next", keys.SUCCESS))
    outcome = {"steps": n, "max_steps": steps, "stages": {}}
    for s in stages:
        flags = success.get(s).reshape(-1)
        hit = torch.nonzero(flags).reshape(-1)
        outcome["stages"][s] = {
            "final": bool(flags[-1]),
            "first_step": int(hit[0]) + 1 if hit.numel() else None,
        }
    outcome["terminated"] = bool(td.get(("next", keys.TERMINATED))[-1])
    outcome["truncated"] = bool(td.get(("next", keys.TRUNCATED))[-1])
    return frames, stages, outcome


def make_grid(frames: list[dict], n_frames: int):
    """The keyframe grid as a PIL image (see the module docstring)."""
    from PIL import Image, ImageDraw, ImageFont

    picks = [frames[i] for i in keyframe_indices(len(frames), n_frames)]
    h, w = picks[0]["views"][0].shape[:2]
    n_rows = len(picks[0]["views"])
    grid = Image.new("RGB", grid_size(len(picks), h, w, n_rows), "white")
    draw = ImageDraw.Draw(grid)
    font = ImageFont.load_default()
    for r, name in enumerate(ROW_NAMES[:n_rows]):
        y = LABEL_H + GAP + r * (h + GAP)
        draw.text((2, y + h // 2), name, fill="black", font=font, anchor="lm")
    for c, frame in enumerate(picks):
        x = ROW_LABEL_W + GAP + c * (w + GAP)
        draw.text((x + 1, LABEL_H // 2 + 1), f"t={frame['step']} {frame['stage']}", fill="black", font=font, anchor="lm")
        for r, view in enumerate(frame["views"]):
            grid.paste(Image.fromarray(view), (x, LABEL_H + GAP + r * (h + GAP)))
    return grid, [f["step"] for f in picks]


def gif_frames(frames: list[dict], every: int = 2, scale: float = 1.0) -> list[np.ndarray]:
    """Three views side by side (white gaps) for every ``every``-th frame, the last included."""
    from PIL import Image

    idx = list(range(0, len(frames), max(1, every)))
    if idx[-1] != len(frames) - 1:
        idx.append(len(frames) - 1)
    out = []
    for i in idx:
        views = frames[i]["views"]
        h = views[0].shape[0]
        gap = np.full((h, GAP, 3), 255, dtype=np.uint8)
        row = np.concatenate([part for v in views for part in (v, gap)][:-1], axis=1)
        if scale != 1.0:
            img = Image.fromarray(row)
            row = np.asarray(img.resize((max(1, round(img.width * scale)), max(1, round(img.height * scale))), Image.LANCZOS))
        out.append(row)
    return out


def _atomic_write(path: Path, write) -> None:
    """``write(tmp_path)`` to a temporary file beside ``path``, then rename it over ``path``."""
    from tdhd_rl._io import atomic_path

    with atomic_path(path, prefix=f".{path.stem}.") as tmp:
        write(str(tmp))


def main(argv=None) -> dict:
    args = parse_args(argv)
    frames, stages, outcome = run_episode(args.task, args.seed, args.image_size, args.max_steps)

    out = Path(args.out)
    grid, picked = make_grid(frames, args.frames)
    _atomic_write(out, lambda tmp: grid.save(tmp, format="PNG"))
    summary = {"png": str(out), "png_size": grid.size, "keyframes": picked, "outcome": outcome, "gif": None}

    if args.gif:
        import imageio.v2 as imageio

        gif = Path(args.gif)
        clip = gif_frames(frames, args.gif_every, args.gif_scale)
        # ms per frame (imageio's pillow plugin); GIF stores centiseconds, so round to 10 ms
        duration = max(10, int(round(100.0 / args.fps)) * 10)
        _atomic_write(gif, lambda tmp: imageio.mimsave(tmp, clip, format="GIF", duration=duration, loop=0))
        summary["gif"] = str(gif)
        summary["gif_frames"] = len(clip)
        summary["gif_fps"] = 1000.0 / duration

    print(f"task {args.task} seed {args.seed}: {outcome['steps']} steps (limit {outcome['max_steps']}), "
          f"terminated={outcome['terminated']} truncated={outcome['truncated']}")
    for s in stages:
        st = outcome["stages"][s]
        first = "never" if st["first_step"] is None else f"first at step {st['first_step']}"
        print(f"  stage {s:8s} success at end={st['final']!s:5s} ({first})")
    print(f"wrote {out} ({grid.size[0]}x{grid.size[1]} px, {out.stat().st_size / 1024:.0f} KiB, "
          f"keyframes at steps {picked})")
    if args.gif:
        print(f"wrote {gif} ({summary['gif_frames']} frames, {duration} ms each = {summary['gif_fps']:.1f} fps, "
              f"{gif.stat().st_size / 1024:.0f} KiB)")
    return summary


if __name__ == "__main__":
    main(sys.argv[1:])
