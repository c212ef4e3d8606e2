"""How an image policy locates its target on demonstration frames, and how much it takes from its proprioception.

Three measurements on a demonstration split's episodes (image policies with a localization
head, ``policy=pi0_localize``; the first stage is the reach, whose target is the suite's first
tracked point, the needle midpoint):

1. **The head's error by phase**: the xy error [mm] of each view's estimate of the first tracked
   point at the reset frame, on the frames before the first stage ends (the arm has not touched
   the object) and after it. After the grasp the object moves with the instrument, so the
   proprioception alone places it: an error averaged over whole episodes hides how well the
   views locate the object where that is what a reach needs.
2. **The chunk's aim, open loop**: from every ``--every``-th frame within a chunk of the first
   stage's end, the chunk's ``--side`` TCP target at the step where the expert's first stage
   ends, against the expert's action there (xy, mm; signed mean and median of the norm), by how
   many steps ahead that is. Closed loop, ``scripts/reach_approach.py`` measures the same
   reach from the policy's own states.
3. **The response to a shifted proprioception**: on frames of the first stage, the measured
   ``--side`` TCP position in ``("observation", "state")`` is moved by ``--shift-mm`` along x
   (nothing else: the views, the instruction and the joint angles are the frame's) and each
   view's estimate and the chunk (one noise, the same for both) are compared. A fixed exterior
   camera's estimate should not move; a chunk that aims at the object should not either. The
   ratio (shift of the output / shift of the input) is how much of a position the policy takes
   from its proprioception.

    python scripts/demo_localization.py --checkpoint runs/image/needle_suite_w128/policy.pt \\
        --data-dir data/needle_img_suite --task needle --episodes 40
"""
from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from tdhd_rl import keys
from tdhd_rl._io import write_text_atomic
from tdhd_rl.data.dataset import episode_files
from tdhd_rl.data.hdf5 import read_episode
from tdhd_rl.envs.tasks.spec import ACTION_LAYOUT, layout_start, tcp_position_dims
from tdhd_rl.modules import load_policy
from tdhd_rl.transforms import FixedHorizon, gated_policy


def head_estimates(policy, frames) -> np.ndarray:
    """Each view's estimate ``[N, V, 2]`` (xy of the first tracked point, metres) of ``frames``."""
    return policy.encoder.localize(frames)[..., :2].numpy()


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data-dir", required=True)
    p.add_argument("--task", default="needle")
    p.add_argument("--split", default="test", choices=["train", "test"])
    p.add_argument("--episodes", type=int, default=40)
    p.add_argument("--every", type=int, default=3, help="every n-th frame for the error by phase")
    p.add_argument("--side", default="left", choices=["left", "right"], help="the arm whose measured TCP is shifted")
    p.add_argument("--shift-mm", type=float, default=5.0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json", default=None, help="also write the numbers here")
    args = p.parse_args(argv)
    if args.episodes < 1 or args.every < 1:
        p.error(f"--episodes and --every must be >= 1, got {args.episodes} and {args.every}")
    torch.set_num_threads(args.threads)
    policy = load_policy(args.checkpoint).eval()
    if policy.encoder.localization_head is None:
        p.error(f"{args.checkpoint} has no localization head (train it with policy=pi0_localize)")
    files = episode_files(args.data_dir, [args.task], args.split)[: args.episodes]
    if not files:
        p.error(f"no {args.split} episodes of task {args.task!r} under {args.data_dir}")
    actor = gated_policy(policy, FixedHorizon(policy.config.horizon, num_samples=1))
    dim = tcp_position_dims(args.side)[0]
    target = layout_start(ACTION_LAYOUT, f"{args.side}_pos")  # its x in the action
    cams = list(policy.config.cameras)
    errors = {"reset": [], "first stage": [], "after it": []}
    shift_head, shift_chunk = [], []
    aim = {}  # steps ahead // 6 -> [(dx, dy)] mm
    horizon = policy.config.horizon
    for path in files:
        ep = read_episode(path)
        stage = ep[keys.STAGE].numpy()
        end = int(np.argmax(stage > 0)) if (stage > 0).any() else len(stage)
        if end < len(stage):  # the chunk's aim at the first stage's end, open loop
            expert_end = ep[keys.ACTION][end, target:target + 2].numpy()
            for t in range(max(0, end - horizon + 1), end, args.every):
                torch.manual_seed(t)
                with torch.no_grad():
                    chunk = actor(ep[t].clone())[keys.CHUNK].numpy()
                aim.setdefault((end - t) // 6, []).append((chunk[end - t, target:target + 2] - expert_end) * 1000)
        idx = list(range(0, len(ep), args.every))
        frames = ep[idx]
        err = np.linalg.norm(head_estimates(policy, frames) - frames[keys.OBJECT_LABELS][:, None, :2].numpy(), axis=-1) * 1000
        for j, t in enumerate(idx):
            errors["first stage" if t < end else "after it"].append(err[j])
            if t == 0:
                errors["reset"].append(err[j])
        for t in sorted({end // 3, end // 2, 2 * end // 3}):
            base = ep[t:t + 1].clone()
            moved = base.clone()
            state = moved[keys.STATE].clone()
            state[:, dim] += args.shift_mm / 1000
            moved[keys.STATE] = state
            shift_head.append((head_estimates(policy, moved) - head_estimates(policy, base))[0, :, 0] * 1000 / args.shift_mm)
            chunks = []
            for td in (base, moved):
                torch.manual_seed(0)  # the same noise for both
                with torch.no_grad():
                    chunks.append(actor(td[0].clone())[keys.CHUNK][:, target].numpy())
            shift_chunk.append((chunks[1] - chunks[0]) * 1000 / args.shift_mm)
    summary = {"checkpoint": args.checkpoint, "episodes": len(files), "cameras": cams,
               "head_error_xy_mm": {name: {"frames": len(e), "median": [round(float(v), 2) for v in np.median(e, 0)],
                                           "p90": [round(float(v), 2) for v in np.percentile(e, 90, 0)]} for name, e in errors.items() if e},
               "aim_xy_mm": {f"{6 * b}-{6 * b + 5} steps ahead": {
                   "frames": len(aim[b]), "signed_mean": [round(float(v), 2) for v in np.mean(aim[b], 0)],
                   "median_norm": round(float(np.median(np.linalg.norm(aim[b], axis=-1))), 2),
                   "p90_norm": round(float(np.percentile(np.linalg.norm(aim[b], axis=-1), 90)), 2)} for b in sorted(aim)},
               "head_shift_ratio": [round(float(v), 2) for v in np.median(shift_head, 0)],
               "chunk_shift_ratio": {"first_step": float(np.median([c[0] for c in shift_chunk])),
                                     "last_step": float(np.median([c[-1] for c in shift_chunk])),
                                     "mean": float(np.median([c.mean() for c in shift_chunk]))}}
    print(f"{args.checkpoint}: {len(files)} {args.split} episodes of {args.task}; cameras {cams}")
    for name, e in summary["head_error_xy_mm"].items():
        print(f"  head xy error, {name:11s} ({e['frames']:5d} frames): median {e['median']} mm, p90 {e['p90']} mm")
    print(f"  the chunk's {args.side} target at the first stage's end vs the expert's (xy, open loop):")
    for name, a in summary["aim_xy_mm"].items():
        print(f"    {name:17s} ({a['frames']:4d} frames): median {a['median_norm']} mm, p90 {a['p90_norm']} mm, "
              f"signed mean {a['signed_mean']} mm")
    print(f"  a {args.shift_mm:g} mm shift of the measured {args.side} TCP (x) moves, per mm:")
    print(f"    each view's estimate {summary['head_shift_ratio']}")
    c = summary["chunk_shift_ratio"]
    print(f"    the chunk's {args.side} target: first step {c['first_step']:.2f}, last step {c['last_step']:.2f}, "
          f"mean over the chunk {c['mean']:.2f}")
    if args.json:
        write_text_atomic(args.json, json.dumps(summary, indent=1))
    return summary


if __name__ == "__main__":
    main()
