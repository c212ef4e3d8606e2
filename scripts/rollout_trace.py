"""Follow a policy closed loop on a task env, step by step, relative to the point an arm works at.

Executes ``--s`` actions of every chunk (no latency) on ``make_env(task, privileged=True)`` in
the checkpoint's observation mode, and prints per step: the arm's measured TCP minus the point
(privileged ``--point``, e.g. the needle grasp point or the next connection to cut), the
commanded target minus the point, the jaw command and the measured jaw opening, in mm. Per
episode: success, steps, and the steps where the jaw command crossed to closed (where the arm
was then, and the privileged ``--counters`` then, e.g. the tissue's ``cuts tears connections``),
and for how many steps each closing command was held before the command reopened (a rate-
limited jaw needs several to finish a closure).
A policy in the estimated object frame (``delta_reference="estimate"``) also reports, at each
replan, how far its own estimate of the arm's reference (the point its chunk is relative to) is
from ``--point``: perception's share of where the arm goes; ``--oracle-estimate`` gives it the
simulator's noise-free object labels instead (``Suite.tracked_truth``, what its head was trained
to predict): what the policy's actions do with a perfect estimate. ``--jaw-hold N`` executes each
chunk through :class:`~tdhd_rl.transforms.JawClosureHold` (evaluate's ``jaw_hold=N``): a closing
jaw command held N steps. docs/results.md reads the needle pick, the tissue reach and resection
this way.

    python scripts/rollout_trace.py --checkpoint checkpoints/needle_state.pt --task needle_pick \\
        --arm left --point left_grasp_point --episodes 4 --verbose
    python scripts/rollout_trace.py --checkpoint checkpoints/tissue_state.pt --task tissue_resection \\
        --arm right --point cut_target --episodes 4
    python scripts/rollout_trace.py --checkpoint checkpoints/tissue_image.pt --task tissue_resection \\
        --arm right --point cut_target --episodes 8 --counters cuts tears connections [--oracle-estimate]
"""
from __future__ import annotations

import argparse

import numpy as np
import torch
from tensordict import NonTensorStack

from tdhd_rl import keys
from tdhd_rl.envs import make_env
from tdhd_rl.envs.tasks.motion import JAW_MIDDLE as CLOSED  # a jaw command below it counts as "close"
from tdhd_rl.envs.tasks.spec import ACTION_LAYOUT, layout_start
from tdhd_rl.modules import load_policy
from tdhd_rl.transforms import JawClosureHold

#: target position dims and jaw dim of each arm
ARMS = {arm: (slice(layout_start(ACTION_LAYOUT, f"{arm}_pos"), layout_start(ACTION_LAYOUT, f"{arm}_pos") + 3),
              layout_start(ACTION_LAYOUT, f"{arm}_jaw")) for arm in ("left", "right")}


def estimate_dims(policy, arm: str) -> list[int] | None:
    """The ``("vla_action", "object_estimate")`` dims ``arm``'s TCP targets are relative to, or
    None where the policy does not predict in its estimated object frame."""
    frame = policy.action_frame
    if frame.reference != "estimate":
        return None
    pos = ARMS[arm][0]
    dims = dict(zip(frame.action_dims.tolist(), frame.state_dims.tolist()))
    return [dims[d] for d in range(pos.start, pos.stop)] if all(d in dims for d in range(pos.start, pos.stop)) else None


def oracle_estimate(policy, env) -> None:
    """Replace ``policy``'s object estimate (the localization head's, the frame its chunk is
    relative to and its estimate token) with ``env``'s noise-free object labels at each call."""
    normalizer = policy.encoder.localization_head.normalizer

    def truth(points, norm_state):
        labels = torch.as_tensor(env.suite.tracked_truth(env.scene), dtype=torch.float32)
        return normalizer.normalize(labels).expand(points.shape[0], -1)

    policy.encoder.object_estimate = truth


def episode(policy, task: str, seed: int, s: int, arm: str, point: str, verbose: bool, counters=(), oracle: bool = False,
            jaw_hold: int = 0) -> dict:
    env = make_env(task, observation=policy.observation, privileged=True, seed=seed, image_size=tuple(policy.config.image_size))
    policy.sampler.generator.manual_seed(seed)  # its noise: an episode is the same whichever episodes ran before it
    if oracle:
        oracle_estimate(policy, env)
    unnormalize = policy.unnormalizer(chunk_key=keys.SAMPLES)
    hold = JawClosureHold(jaw_hold, chunk_key=keys.SAMPLES) if jaw_hold else None
    pos, jaw = ARMS[arm]
    reference = estimate_dims(policy, arm)
    td, t, closes, rows, prev, estimate_mm = env.reset(), 0, [], [], 1.0, []
    missing = [c for c in counters if c not in td[keys.PRIVILEGED].keys()]
    if missing:
        env.close()
        raise KeyError(f"--counters {missing} are not privileged entries of {task}; choose from {sorted(td[keys.PRIVILEGED].keys())}.")
    stages = list(td[keys.SUCCESS].keys())
    success = False
    try:
        while t < env.max_steps and not success and not bool(td[keys.DONE]):
            obs = td.clone().unsqueeze(0)
            obs[keys.INSTRUCTION] = NonTensorStack(td[keys.INSTRUCTION])
            with torch.no_grad():
                out = unnormalize(policy(obs))
                if hold is not None:
                    out[keys.EXEC_LEN] = torch.full(out.batch_size, s, dtype=torch.int64)
                    out = hold(out)
                chunk = out[keys.SAMPLES][0, 0]
            if reference is not None and point in td[keys.PRIVILEGED].keys():
                error = out[keys.OBJECT_ESTIMATE][0, reference].numpy() - td[keys.PRIVILEGED, point].numpy()
                estimate_mm.append(np.round(error * 1e3, 1).tolist())
            for k in range(s):
                priv = td[keys.PRIVILEGED]
                if point not in priv.keys():
                    raise KeyError(f"--point {point!r} is not a privileged entry of {task}; choose one of {sorted(priv.keys())}.")
                ref, tcp = priv[point].numpy(), priv[f"tcp_{arm}_pos"].numpy()
                action = chunk[k]
                row = dict(t=t, k=k, tcp_mm=np.round((tcp - ref) * 1e3, 1).tolist(),
                           target_mm=np.round((action[pos].numpy() - ref) * 1e3, 1).tolist(),
                           jaw_command=round(float(action[jaw]), 2), jaw=round(float(priv[f"jaw_{arm}"].mean()), 2))
                rows.append(row)
                if float(action[jaw]) < CLOSED <= prev:
                    closes.append((t, row["tcp_mm"], {c: float(priv[c].reshape(-1)[0]) for c in counters}))
                prev = float(action[jaw])
                if verbose:
                    print(f"  t={t:3d} k={k:2d} tcp-point={row['tcp_mm']} target-point={row['target_mm']} "
                          f"jaw command {row['jaw_command']:.2f} jaw {row['jaw']:.2f}")
                td["action"] = action
                td = env.step(td)["next"]
                t += 1
                success = bool(td[keys.SUCCESS, stages[-1]])
                if success or bool(td[keys.DONE]):
                    break
        final = {c: float(td[keys.PRIVILEGED, c].reshape(-1)[0]) for c in counters}
    finally:
        env.close()
    return {"seed": seed, "success": success, "steps": t, "closes": closes, "trace": rows, "estimate_mm": estimate_mm,
            "final": final, "closed_for": closed_runs([r["jaw_command"] for r in rows])}


def closed_runs(commands) -> list[int]:
    """The lengths of the runs of consecutive jaw commands below :data:`CLOSED`.

    >>> closed_runs([0.5, 0.0, 0.1, 0.5, 0.0, 0.5, 0.0])
    [2, 1, 1]
    """
    runs, n = [], 0
    for c in commands:
        if c < CLOSED:
            n += 1
        elif n:
            runs.append(n)
            n = 0
    return runs + ([n] if n else [])


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--task", default="needle_pick")
    p.add_argument("--arm", default="left", choices=sorted(ARMS))
    p.add_argument("--point", default="left_grasp_point", help="privileged entry the positions are relative to")
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--seed", type=int, default=1000, help="episode i uses seed + i")
    p.add_argument("--s", type=int, default=25, help="actions executed per chunk")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--verbose", action="store_true", help="print every step")
    p.add_argument("--counters", nargs="*", default=(), help="privileged entries printed at each jaw closure (e.g. cuts tears connections)")
    p.add_argument("--jaw-hold", type=int, default=0, help="a closing jaw command held this many steps (0: off)")
    p.add_argument("--oracle-estimate", action="store_true",
                   help="a policy in the estimated object frame: the simulator's object labels in place of its head's estimate")
    args = p.parse_args(argv)
    for name in ("episodes", "s", "threads"):
        if getattr(args, name) < 1:
            p.error(f"--{name} must be at least 1, got {getattr(args, name)}")
    if args.jaw_hold < 0:
        p.error(f"--jaw-hold must be at least 0, got {args.jaw_hold}")
    torch.set_num_threads(args.threads)
    policy = load_policy(args.checkpoint).eval()
    if args.oracle_estimate and policy.config.delta_reference != "estimate":
        p.error(f"--oracle-estimate: {args.checkpoint} predicts in the {policy.config.delta_reference!r} frame, not the estimated one")
    if not 1 <= args.s <= policy.config.horizon:
        p.error(f"--s must be in [1, {policy.config.horizon}] (the policy's horizon), got {args.s}")
    out = []
    for i in range(args.episodes):
        ep = episode(policy, args.task, args.seed + i, args.s, args.arm, args.point, args.verbose, args.counters,
                     args.oracle_estimate, args.jaw_hold)
        closes = ", ".join(f"t={t} at {np.round(mm, 1).tolist()}" + (f" {count}" if count else "")
                           for t, mm, count in ep["closes"][:8]) or "none"
        print(f"seed {ep['seed']}: {'success' if ep['success'] else 'FAIL'} after {ep['steps']} steps"
              + (f" {ep['final']}" if ep["final"] else "") + f"; jaw closes ({args.arm} TCP - {args.point}, mm): {closes}", flush=True)
        if ep["closed_for"]:
            print(f"  the closing commands held for (steps): {ep['closed_for'][:12]}", flush=True)
        if ep["estimate_mm"]:
            print(f"  its estimate of the {args.arm} arm's reference - {args.point} at the replans (mm): "
                  f"{ep['estimate_mm'][:12]}", flush=True)
        out.append(ep)
    print(f"success {sum(e['success'] for e in out)}/{len(out)}")
    runs = [n for e in out for n in e["closed_for"]]
    if runs:
        print(f"closing commands: {len(runs)}, held a median {np.median(runs):.0f} steps, {np.mean(np.array(runs) == 1):.0%} of them one step only")
    return {"episodes": out}


if __name__ == "__main__":
    main()
