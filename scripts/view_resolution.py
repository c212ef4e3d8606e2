"""Where precision lives: how large the target is in each camera view, at the start of the reach
and at the moment it succeeds.

For ``--episodes`` reach episodes of the scripted expert (``<suite>_reach``, evaluation seeds from
``--seed``), at the first step and at the step the reach's predicate first holds, it takes the
suite's first tracked point (the needle midpoint, the lesion point) and, for each camera, its
depth along the optical axis, whether it is inside the field of view, and what one pixel
spans there at each ``--sizes`` resolution (mm per pixel = 2 depth tan(fov / 2) / H). Printed
per view and moment: the median mm/px, the pixels a 2 mm error spans (the localization a 90%
reach needs: scripts/localization_error.py), and the share of episodes the target is in view.
Nothing is rendered: the geometry is the renderer's (the scene's cameras, their vertical field
of view and aspect ratio).

    python scripts/view_resolution.py --suite needle --episodes 20 --sizes 64 96 128 --out view_resolution.json
"""
from __future__ import annotations

import argparse
import json
import math

import numpy as np
import torch

from tdhd_rl import keys
from tdhd_rl._io import write_text_atomic
from tdhd_rl.envs import make_env, make_expert
from tdhd_rl.envs.geometry import quat_to_matrix
from tdhd_rl.envs.scene import SIM_SCALE
from tdhd_rl.envs.tasks import SUITES

PRECISION_MM = 2.0  #: the localization error a 90% needle reach tolerates (docs/results.md)
MOMENTS = ("start", "reach")


def camera_frames(scene) -> dict:
    """``{camera: (eye [3], forward [3], up [3])}`` in metres, as :meth:`PlatformScene.render` looks."""
    cfg, c = scene.cfg, scene.client
    eye, target = np.array(cfg.exterior_eye), np.array(cfg.exterior_target)
    out = {keys.EXTERIOR: (eye, (target - eye) / np.linalg.norm(target - eye), np.array([0.0, 0.0, 1.0]))}
    for cam, side in ((keys.LEFT_WRIST, "left"), (keys.RIGHT_WRIST, "right")):
        arm = scene.arms[side]
        st = c.getLinkState(arm["body"], arm["camera"], computeForwardKinematics=True)
        m = quat_to_matrix(np.array(st[5]))
        out[cam] = (np.array(st[4]) / SIM_SCALE, m[:, 2], -m[:, 1])  # optical axis link +z, image up link -y
    return out


def view_of(point: np.ndarray, eye, forward, up, fov_deg: float, aspect: float) -> dict:
    """Depth of ``point`` along the optical axis [m] and whether it is inside the view frustum."""
    d = point - eye
    depth = float(d @ forward)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    true_up = np.cross(right, forward)
    t = math.tan(math.radians(fov_deg) / 2)
    inside = depth > 0 and abs(d @ true_up) <= depth * t and abs(d @ right) <= depth * t * aspect
    return {"depth": depth, "in_view": bool(inside)}


def episode(suite: str, seed: int) -> dict:
    """The target's geometry in every view at the reach's first step and where it succeeds."""
    spec = SUITES[suite]
    env = make_env(f"{suite}_{spec.stages[0]}", privileged=True, seed=seed)
    expert = make_expert(env)
    scene, cfg = env.scene, env.scene.cfg
    aspect = cfg.image_size[1] / cfg.image_size[0]

    def measure() -> dict:
        point = spec.tracked_truth(scene)[:3]
        return {cam: view_of(point, *frame, cfg.fov, aspect) for cam, frame in camera_frames(scene).items()}

    td = env.reset()
    out = {"start": measure(), "reach": None}
    for _ in range(env.max_steps):
        td = expert(td)
        td.set(keys.RENDER, torch.tensor(False))
        td = env.step(td)["next"]
        if bool(td[keys.SUCCESS, spec.stages[0]]):
            out["reach"] = measure()
            break
    env.close()
    return out


def summarize(episodes: list[dict], sizes, fov_deg: float) -> dict:
    t = math.tan(math.radians(fov_deg) / 2)
    table = {}
    for moment in MOMENTS:
        rows = [ep[moment] for ep in episodes if ep[moment] is not None]
        for cam in keys.CAMERAS:
            depths = np.array([r[cam]["depth"] for r in rows if r[cam]["in_view"]])
            entry = {"episodes": len(rows), "in_view": float(np.mean([r[cam]["in_view"] for r in rows])) if rows else 0.0}
            if len(depths):
                entry["depth_m"] = float(np.median(depths))
                for h in sizes:
                    mm_px = 2 * entry["depth_m"] * t / h * 1000.0
                    entry[f"mm_per_px@{h}"] = mm_px
                    entry[f"px_per_{PRECISION_MM:g}mm@{h}"] = PRECISION_MM / mm_px
            table[f"{moment}/{cam}"] = entry
    return table


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--suite", default="needle", choices=sorted(SUITES))
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=1000, help="first seed (the evaluation seeds start at 1000)")
    p.add_argument("--sizes", type=int, nargs="+", default=[64, 96, 128], help="image heights [px]")
    p.add_argument("--out", default=None, help="write the table as JSON here")
    args = p.parse_args(argv)
    if args.episodes < 1:
        p.error(f"--episodes must be >= 1, got {args.episodes}")
    if any(h < 1 for h in args.sizes):
        p.error(f"--sizes must be positive, got {args.sizes}")
    episodes = [episode(args.suite, args.seed + i) for i in range(args.episodes)]
    fov = make_env(f"{args.suite}_{SUITES[args.suite].stages[0]}").scene.cfg.fov
    table = summarize(episodes, args.sizes, fov)
    print(f"{args.suite}: the target (first tracked point) in each view, {args.episodes} reach episodes from seed {args.seed}")
    header = ["moment/view", "in view", "depth [m]"] + [f"mm/px @{h}" for h in args.sizes] + [f"px per {PRECISION_MM:g} mm @{h}" for h in args.sizes]
    print("  ".join(f"{h:>16}" for h in header))
    for name, e in table.items():
        cells = [name, f"{e['in_view']:.0%}", f"{e.get('depth_m', float('nan')):.3f}"]
        cells += [f"{e.get(f'mm_per_px@{h}', float('nan')):.2f}" for h in args.sizes]
        cells += [f"{e.get(f'px_per_{PRECISION_MM:g}mm@{h}', float('nan')):.2f}" for h in args.sizes]
        print("  ".join(f"{c:>16}" for c in cells))
    result = {"suite": args.suite, "episodes": args.episodes, "seed": args.seed, "fov_deg": fov, "table": table}
    if args.out:
        write_text_atomic(args.out, json.dumps(result, indent=2))
        print(f"wrote {args.out}")
    return result


if __name__ == "__main__":
    main()
