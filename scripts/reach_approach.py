"""How close a policy's left TCP gets to the needle in ``needle_reach`` episodes, and from where.

Runs a checkpoint with a fixed horizon ``--s`` on ``--episodes`` episodes (seeds from ``--seed``,
privileged simulator state on) and prints, per episode, whether it reached and the TCP's
closest approach to the needle midpoint: distance, its horizontal part (xy) and its height
above the midpoint (z), and its signed x and y: their mean over the episodes is the reach's
bias. A reach that fails with a small z and a large xy came down beside the needle; one with a
large z never descended. ``--expert`` drives the same seeds with the scripted expert instead
(its bias is the floor: the arm's tracking error). A policy in the estimated object frame
(``delta_reference="estimate"``) also reports, at each replan, how far its own estimate of the
midpoint (the reference its chunk is relative to) is from the midpoint in xy: perception's share
of the miss; ``--estimate-cameras`` makes that reference from other views' estimates than the
ones it was trained with (a diagnostic: which views' estimates hold up on its own states).

    python scripts/reach_approach.py --checkpoint checkpoints/pi0_needle.pt --episodes 16 --s 10
    python scripts/reach_approach.py --checkpoint checkpoints/pi0_needle.pt --episodes 16 --expert
"""
from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from tdhd_rl import keys
from tdhd_rl._io import write_text_atomic
from tdhd_rl.envs import TASKS, make_env, make_expert
from tdhd_rl.envs.tasks.needle import needle_frame
from tdhd_rl.modules import load_policy
from tdhd_rl.transforms import FixedHorizon, gated_policy


def episode(policy, actor, seed: int, s: int, expert: bool = False) -> dict:
    """One reach episode, executing the first ``s`` steps of each chunk of ``actor``
    (:func:`gated_policy`: the chunk in the env's units, TCP positions absolute), or
    (``expert``) the scripted expert's actions."""
    env = make_env("needle_reach", seed=seed, privileged=True, image_size=tuple(policy.config.image_size),
                   observation=policy.observation)
    driver = make_expert(env) if expert else None
    td = env.reset()
    best, steps, reached, estimate_errors = None, 0, False, []
    max_steps = TASKS["needle_reach"].max_steps
    while steps < max_steps and not reached:
        if driver is None:
            with torch.no_grad():
                out = actor(td.clone())
            chunk = out[keys.CHUNK][:s]
            if keys.OBJECT_ESTIMATE in out.keys(True):
                error = out[keys.OBJECT_ESTIMATE][:2].numpy() - needle_frame(env.scene)["midpoint"][:2]
                estimate_errors.append(float(np.linalg.norm(error) * 1000))
        else:
            chunk = [None] * s
        for action in chunk:
            td = env.step(td.set(keys.ACTION, action) if driver is None else driver(td))["next"]
            steps += 1
            tcp, _ = env.scene.tcp_pose("left")
            offset = tcp - needle_frame(env.scene)["midpoint"]
            if best is None or np.linalg.norm(offset) < np.linalg.norm(best):
                best = offset
            reached = bool(td[keys.SUCCESS, "reach"])
            if reached or steps >= max_steps:
                break
    env.close()
    return {"seed": seed, "reached": reached, "steps": steps, "closest_mm": float(np.linalg.norm(best) * 1000),
            "xy_mm": float(np.linalg.norm(best[:2]) * 1000), "z_mm": float(best[2] * 1000),
            "x_mm": float(best[0] * 1000), "y_mm": float(best[1] * 1000), "estimate_xy_mm": estimate_errors}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--episodes", type=int, default=16)
    p.add_argument("--seed", type=int, default=1000, help="first evaluation seed")
    p.add_argument("--s", type=int, default=10, help="executed steps per chunk")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--expert", action="store_true", help="the scripted expert drives (the checkpoint sets the env's views)")
    p.add_argument("--json", default=None, help="also write the episodes here")
    p.add_argument("--estimate-cameras", nargs="*", default=None,
                   help="a policy in the estimated object frame: average these views' estimates instead (none given: all)")
    args = p.parse_args(argv)
    if args.episodes < 1:
        p.error(f"--episodes must be >= 1, got {args.episodes}")
    torch.set_num_threads(args.threads)
    policy = load_policy(args.checkpoint).eval()
    if args.estimate_cameras is not None:
        if policy.config.delta_reference != "estimate":
            p.error(f"--estimate-cameras: {args.checkpoint} predicts in the {policy.config.delta_reference!r} frame, not the estimated one")
        unknown = [c for c in args.estimate_cameras if c not in policy.config.cameras]
        if unknown:
            p.error(f"--estimate-cameras {unknown}: not among the policy's cameras {list(policy.config.cameras)}")
        policy.config.estimate_cameras = tuple(args.estimate_cameras)  # the encoder reads the same config
    if not 1 <= args.s <= policy.config.horizon:
        p.error(f"--s must be in [1, {policy.config.horizon}], got {args.s}")
    actor = gated_policy(policy, FixedHorizon(args.s, num_samples=1))
    rows = []
    for i in range(args.episodes):
        row = episode(policy, actor, args.seed + i, args.s, expert=args.expert)
        rows.append(row)
        print(f"seed {row['seed']}: reached {row['reached']!s:5} in {row['steps']:3d} steps; closest "
              f"{row['closest_mm']:5.1f} mm (xy {row['xy_mm']:5.1f}: x {row['x_mm']:5.1f}, y {row['y_mm']:5.1f}; "
              f"z {row['z_mm']:5.1f})" + (f"; its estimate's xy error at the replans {np.round(row['estimate_xy_mm'], 1).tolist()} mm"
                                           if row["estimate_xy_mm"] else ""), flush=True)
    summary = {"checkpoint": args.checkpoint, "driver": "expert" if args.expert else "policy", "s": args.s, "episodes": rows,
               "estimate_cameras": list(policy.config.estimate_cameras) if policy.config.delta_reference == "estimate" else None,
               "mean_offset_xy_mm": [float(np.mean([r["x_mm"] for r in rows])), float(np.mean([r["y_mm"] for r in rows]))],
               "reach_rate": float(np.mean([r["reached"] for r in rows])),
               "median_xy_mm": float(np.median([r["xy_mm"] for r in rows])),
               "median_xy_failed_mm": float(np.median([r["xy_mm"] for r in rows if not r["reached"]] or [np.nan]))}
    print(f"{summary['driver']}: reached {summary['reach_rate']:.0%}; closest approach median xy {summary['median_xy_mm']:.1f} mm "
          f"(failed episodes: {summary['median_xy_failed_mm']:.1f} mm); mean offset (x, y) "
          f"({summary['mean_offset_xy_mm'][0]:.2f}, {summary['mean_offset_xy_mm'][1]:.2f}) mm")
    if args.json:
        write_text_atomic(args.json, json.dumps(summary, indent=1))
    return summary


if __name__ == "__main__":
    main()
