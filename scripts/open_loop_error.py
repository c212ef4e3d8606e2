"""Open-loop error of a policy on demonstration frames: how far its chunk is from the expert's.

For every ``--every``-th frame of the first ``--episodes`` episodes of a split, draw ``--samples``
chunks (independent noises) and compare the ``--arm``'s TCP target (left by default) of chunk
step k with the expert's action k steps later, in mm; ``--stage`` keeps only the frames of one
stage of a whole-suite episode (e.g. the tissue's resection, where the right arm cuts), the
phases and end points then being that stage's. And the arm's jaw: how often a chunk's jaw
command switches between closed and open (crosses ``JAW_MIDDLE``)
over the steps the expert's actions cover, against the expert's own switches over the same
steps: a chunk that flickers between the two never lets the jaws finish a closure.
``--oracle-estimate`` (a policy in the estimated object frame) gives the policy the frame's
recorded object labels in place of its head's estimate: the error its actions make alone. Printed per chunk step k (median over frames of the samples' mean
error) and per phase of the episode (first / middle / last third): the sample mean's distance
to the expert ("bias") and the samples' spread around their mean. A policy that is precise
open-loop has a small bias at k = 0, where the expert's action is within ~2 mm of the measured
TCP. Also per phase: how far (in xy) the point where the chunk ends the reach is from where
the expert's ends, on the frames whose chunk covers the episode's last step: the error of the
target the policy located; and the k = 0 bias as a signed vector (x, y, z; median per axis),
which says which way the policy is off. (docs/results.md uses it to find the masked-padding
error, and the reach's aim into the pad.)

    python scripts/open_loop_error.py --checkpoint checkpoints/pi0_needle.pt --data-dir data/needle \\
        --task needle_reach --split test --episodes 16
    python scripts/open_loop_error.py --checkpoint checkpoints/tissue_image.pt --data-dir data/tissue_img_suite \\
        --task tissue --stage resection --arm right --episodes 16
"""
from __future__ import annotations

import argparse
import json

import numpy as np
import torch
from tensordict import NonTensorStack, TensorDict

from tdhd_rl import keys
from tdhd_rl._io import write_text_atomic
from tdhd_rl.data.dataset import episode_files
from tdhd_rl.data.hdf5 import read_episode
from tdhd_rl.envs import TASKS
from tdhd_rl.envs.tasks.motion import JAW_MIDDLE
from tdhd_rl.envs.tasks.spec import ACTION_LAYOUT, layout_start
from tdhd_rl.modules import load_policy

STEPS = (0, 5, 15, 30)  #: chunk steps k reported


def jaw_switches(jaw: np.ndarray) -> np.ndarray:
    """Switches between closed and open along the last axis of jaw commands ``[..., T]``."""
    side = jaw > JAW_MIDDLE
    return (side[..., 1:] != side[..., :-1]).sum(-1)


def chunks(policy, episode: TensorDict, t: int, samples: int, oracle: bool = False) -> np.ndarray:
    """``samples`` absolute chunks ``[samples, H, A]`` from the observation at frame ``t``
    (``oracle``: relative to the frame's recorded object labels, not the head's estimate)."""
    if oracle:
        labels = policy.encoder.localization_head.normalizer.normalize(episode[t][keys.OBJECT_LABELS].float())
        policy.encoder.object_estimate = lambda points, norm_state: labels.expand(points.shape[0], -1)
    # what the policy's observation mode reads (views and/or the tracked object state)
    wanted = policy.config.observation_keys() + ([keys.TRACKED_VALID] if policy.config.reads_state else [])
    obs = TensorDict({key: episode[t][key] for key in wanted}, [])
    obs[keys.STATE] = episode[t][keys.STATE]
    obs = obs.unsqueeze(0).expand(samples).clone()
    obs[keys.INSTRUCTION] = NonTensorStack(*[episode[keys.INSTRUCTION][t]] * samples)
    with torch.no_grad():
        out = policy.unnormalizer(chunk_key=keys.SAMPLES)(policy(obs))  # absolute, in the env's units
    return out[keys.SAMPLES][:, 0].numpy()


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data-dir", required=True)
    p.add_argument("--task", default="needle_reach")
    p.add_argument("--split", default="test", choices=["train", "test"])
    p.add_argument("--episodes", type=int, default=16)
    p.add_argument("--every", type=int, default=4, help="every n-th frame")
    p.add_argument("--samples", type=int, default=8, help="noise samples per frame")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--arm", default="left", choices=["left", "right"], help="whose TCP target is compared")
    p.add_argument("--stage", default=None, help="only the frames of this stage of the task (default: all)")
    p.add_argument("--oracle-estimate", action="store_true",
                   help="a policy in the estimated object frame: the recorded object labels in place of its head's estimate")
    p.add_argument("--json", default=None, help="also write the numbers here")
    args = p.parse_args(argv)
    for name in ("episodes", "every", "samples", "threads"):
        if getattr(args, name) < 1:
            p.error(f"--{name} must be >= 1, got {getattr(args, name)}")
    torch.set_num_threads(args.threads)
    stages = TASKS[args.task].stages if args.task in TASKS else None
    if args.stage is not None and (stages is None or args.stage not in stages):
        p.error(f"--stage {args.stage!r} is not a stage of --task {args.task} ({list(stages or [])})")
    pos = slice(layout_start(ACTION_LAYOUT, f"{args.arm}_pos"), layout_start(ACTION_LAYOUT, f"{args.arm}_pos") + 3)
    jaw = layout_start(ACTION_LAYOUT, f"{args.arm}_jaw")
    policy = load_policy(args.checkpoint).eval()
    if args.oracle_estimate and policy.config.delta_reference != "estimate":
        p.error(f"--oracle-estimate: {args.checkpoint} predicts in the {policy.config.delta_reference!r} frame, not the estimated one")
    policy.set_num_samples(1)  # one trajectory per copy of the observation: `samples` copies per frame
    policy.sampler.generator.manual_seed(0)  # the samples' noise: a rerun gives the same numbers
    files = episode_files(args.data_dir, [args.task], args.split)[: args.episodes]
    if not files:
        raise FileNotFoundError(f"no {args.split} episodes of {args.task} under {args.data_dir}")
    per_k = {k: [] for k in STEPS}
    phases = {name: {"bias": [], "spread": []} for name in ("start", "middle", "end")}
    signed = {name: [] for name in ("start", "middle", "end")}  # k = 0 sample mean - expert, xyz
    # where the chunk says the reach ends against where the expert's ends (frames whose chunk
    # covers the episode's last action): the target the policy located, in xy
    endpoint = {name: [] for name in ("start", "middle", "end")}
    switches = {"policy": [], "expert": []}  # jaw switches per chunk, over the steps the expert's actions cover
    for path in files:
        episode = read_episode(path, images=policy.config.reads_image)
        if args.stage is not None:  # the stage's frames: its actions end where the stage does
            frames = np.flatnonzero(episode[keys.STAGE].numpy().reshape(-1) == stages.index(args.stage))
            if not frames.size:
                continue
            episode = episode[int(frames[0]):int(frames[-1]) + 1]
        actions = episode[keys.ACTION][:, pos].numpy()
        jaws = episode[keys.ACTION][:, jaw].numpy()
        n = actions.shape[0]
        for t in range(0, n, args.every):
            chunk = chunks(policy, episode, t, args.samples, args.oracle_estimate)
            target = chunk[:, :, pos]
            span = min(chunk.shape[1], n - t)
            switches["policy"].append(float(jaw_switches(chunk[:, :span, jaw]).mean()))
            switches["expert"].append(float(jaw_switches(jaws[t:t + span])))
            for k in STEPS:
                if t + k < n and k < target.shape[1]:
                    per_k[k].append(float(np.linalg.norm(target[:, k] - actions[t + k], axis=-1).mean() * 1000))
            mean = target[:, 0].mean(0)
            phase = ("start", "middle", "end")[min(2, 3 * t // n)]
            phases[phase]["bias"].append(float(np.linalg.norm(mean - actions[t]) * 1000))
            signed[phase].append((mean - actions[t]) * 1000)
            phases[phase]["spread"].append(float(np.linalg.norm(target[:, 0] - mean, axis=-1).mean() * 1000))
            if n - 1 - t < target.shape[1]:
                end = target[:, n - 1 - t, :2].mean(0)
                endpoint[phase].append(float(np.linalg.norm(end - actions[n - 1, :2]) * 1000))
    summary = {
        "checkpoint": args.checkpoint, "task": args.task, "stage": args.stage, "arm": args.arm, "oracle_estimate": args.oracle_estimate,
        "split": args.split,
        "episodes": len(files),
        "per_k_median_mm": {k: float(np.median(v)) for k, v in per_k.items() if v},
        "k0_by_phase_median_mm": {name: {m: float(np.median(v)) for m, v in d.items() if v} for name, d in phases.items()},
        "endpoint_xy_median_mm": {name: float(np.median(v)) for name, v in endpoint.items() if v},
        "k0_signed_bias_median_mm": {name: np.median(np.stack(v), axis=0).round(2).tolist() for name, v in signed.items() if v},
        "jaw_switches_per_chunk": {who: float(np.mean(v)) for who, v in switches.items() if v},
    }
    print(f"{args.checkpoint} on {len(files)} {args.split} episodes of {args.task}"
          + (f", stage {args.stage}" if args.stage else "") + (", the recorded labels as its estimate" if args.oracle_estimate else "")
          + f" ({args.arm} TCP target, mm):")
    for k, v in summary["per_k_median_mm"].items():
        print(f"  chunk step k={k:2d}: median error {v:5.2f}")
    for name, d in summary["k0_by_phase_median_mm"].items():
        print(f"  k=0, {name:6s} of the episode: bias {d.get('bias', float('nan')):5.2f}  spread {d.get('spread', float('nan')):5.2f}")
    for name, v in summary["endpoint_xy_median_mm"].items():
        print(f"  end point of the chunk vs the expert's, {name:6s} of the episode: {v:5.2f} in xy")
    for name, v in summary["k0_signed_bias_median_mm"].items():
        print(f"  k=0 policy - expert (x, y, z), {name:6s} of the episode: " + ", ".join(f"{c:+6.2f}" for c in v))
    if summary["jaw_switches_per_chunk"]:
        sw = summary["jaw_switches_per_chunk"]
        print(f"  {args.arm} jaw switches between closed and open per chunk: policy {sw['policy']:.2f}, the expert's actions {sw['expert']:.2f}")
    if args.json:
        write_text_atomic(args.json, json.dumps(summary, indent=1))
    return summary


if __name__ == "__main__":
    main()
