"""How precisely a reach must locate the needle: the scripted expert with a localization error.

The scripted expert of ``needle_reach`` knows where the needle is (privileged state). Here it
is given a wrong belief: its grasp point is displaced in xy by ``delta ~ N(0, sigma^2 I_2)``,
drawn anew every ``--s`` steps (``replan``: a policy that re-locates the needle from its images
at each replan, with independent errors) or once per episode (``persistent``: a fixed bias). Every
other part of the episode is the real one (physics, success check, time limit); the cameras
render only at reset and at the episode's end (nothing looks at them). It prints, per sigma, the reach rate with its Wilson 95%
interval and the median radial error ``sigma * sqrt(2 ln 2)``, the number to compare with the
end-point error that ``scripts/open_loop_error.py`` measures for a policy, and plots the curve.

    python scripts/localization_error.py --sigmas-mm 0 1 2 3 4 5 --episodes 50 --s 10 \
        --plot docs/results/reach_vs_localization_error.png --band-mm 3.6 6.0

``--checkpoint`` replaces the drawn error by a trained image policy's own: every ``--s`` steps
the views are rendered and the policy's localization head estimates the midpoint (averaged over
``--cameras``), and the expert's grasp point is displaced by that estimate's xy error. What the
reach would be if the policy aimed exactly where its head says (the estimated object frame's
ceiling, ``delta_reference="estimate"``):

    python scripts/localization_error.py --checkpoint runs/image/needle_suite_w128/policy.pt \
        --cameras left_wrist --episodes 60 --s 25
"""
from __future__ import annotations

import argparse
import json
import math

import numpy as np
import torch

from tdhd_rl import keys
from tdhd_rl._io import atomic_path, write_text_atomic
from tdhd_rl.envs import make_env
from tdhd_rl.envs.experts import suite_expert_action
from tdhd_rl.envs.tasks.needle import needle_frame
from tdhd_rl.metrics import wilson_interval

#: median of the radius of a 2-D isotropic normal, in units of its per-axis sigma
MEDIAN_RADIUS = math.sqrt(2.0 * math.log(2.0))
MODES = ("replan", "persistent")


def episode(seed: int, sigma: float, s: int, persistent: bool) -> dict:
    """One ``needle_reach`` episode of the expert whose grasp point is off by ``sigma`` [m] per axis."""
    env = make_env("needle_reach", seed=seed, privileged=True)
    rng = np.random.default_rng(seed + 7_000_003)
    td = env.reset()
    offset = np.zeros(2)
    steps = 0
    while not td[keys.DONE]:  # the env ends it: reached (terminated) or out of time (truncated)
        if steps % s == 0 and (not persistent or steps == 0):
            offset = rng.normal(0.0, sigma, 2)
        priv = {k: v.numpy().copy() for k, v in td.get(keys.PRIVILEGED).items()}
        priv["left_grasp_point"][:2] += offset
        action = torch.as_tensor(suite_expert_action(priv))
        td.set(keys.ACTION, action).set(keys.RENDER, torch.tensor(False))
        td = env.step(td)["next"]
        steps += 1
    reached = bool(td[keys.SUCCESS, "reach"])
    env.close()
    return {"seed": seed, "reached": reached, "steps": steps}


def head_episode(seed: int, policy, cameras: list[str], s: int) -> dict:
    """One ``needle_reach`` episode of the expert believing ``policy``'s localization head, whose
    estimate of the midpoint (the mean over ``cameras``) is read off the views every ``s`` steps."""
    views = [policy.config.cameras.index(c) for c in cameras] or list(range(len(policy.config.cameras)))
    env = make_env("needle_reach", seed=seed, privileged=True, image_size=tuple(policy.config.image_size),
                   observation=policy.observation)
    td = env.reset()
    offset, errors, steps = np.zeros(2), [], 0
    while not td[keys.DONE]:
        if steps % s == 0:  # this observation was rendered: locate the needle in it
            estimate = policy.encoder.localize(td.unsqueeze(0))[0, views].mean(0)
            offset = estimate[:2].numpy() - needle_frame(env.scene)["midpoint"][:2]
            errors.append(float(np.linalg.norm(offset)) * 1000.0)
        priv = {k: v.numpy().copy() for k, v in td.get(keys.PRIVILEGED).items()}
        priv["left_grasp_point"][:2] += offset
        # render only the observations the next replan reads
        td.set(keys.ACTION, torch.as_tensor(suite_expert_action(priv))).set(keys.RENDER, torch.tensor((steps + 1) % s == 0))
        td = env.step(td)["next"]
        steps += 1
    reached = bool(td[keys.SUCCESS, "reach"])
    env.close()
    return {"seed": seed, "reached": reached, "steps": steps, "errors_mm": errors}


def run_head(args) -> dict:
    """``--checkpoint``: the reach of the expert aiming where the policy's head locates the needle."""
    from tqdm import tqdm

    from tdhd_rl.modules import load_policy

    policy = load_policy(args.checkpoint).eval()
    if policy.encoder.localization_head is None:
        raise SystemExit(f"--checkpoint {args.checkpoint}: the policy has no localization head (localization_weight = 0).")
    unknown = [c for c in args.cameras if c not in policy.config.cameras]
    if unknown:
        raise SystemExit(f"--cameras {unknown}: not among the policy's cameras {list(policy.config.cameras)}.")
    episodes = [head_episode(args.seed + i, policy, args.cameras, args.s) for i in tqdm(range(args.episodes), leave=False)]
    hits = sum(e["reached"] for e in episodes)
    errors = [x for e in episodes for x in e["errors_mm"]]
    row = {"checkpoint": args.checkpoint, "cameras": args.cameras or list(policy.config.cameras), "s": args.s, "seed": args.seed,
           "episodes": args.episodes, "reached": hits, "reach_rate": hits / args.episodes,
           "ci": list(wilson_interval(hits, args.episodes)), "median_error_mm": float(np.median(errors)),
           "p90_error_mm": float(np.percentile(errors, 90)), "episodes_detail": episodes}
    print(f"expert aiming at the head's estimate ({'+'.join(row['cameras'])}, re-read every {args.s} steps): reached "
          f"{hits}/{args.episodes} = {row['reach_rate']:.0%} [{row['ci'][0]:.0%}, {row['ci'][1]:.0%}]; the estimate's xy error "
          f"at the replans median {row['median_error_mm']:.2f} mm, p90 {row['p90_error_mm']:.2f} mm", flush=True)
    if args.json:
        write_text_atomic(args.json, json.dumps(row, indent=1))
    return row


def plot(results: dict[str, list[dict]], path: str, s: int, episodes: int, band: list[float] | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = {"replan": f"error redrawn every {s} steps (each replan)", "persistent": "error fixed per episode"}
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    for mode, rows in results.items():
        x = [r["median_error_mm"] for r in rows]
        rate = [100 * r["reach_rate"] for r in rows]
        low = [100 * (r["reach_rate"] - r["ci"][0]) for r in rows]
        high = [100 * (r["ci"][1] - r["reach_rate"]) for r in rows]
        ax.errorbar(x, rate, yerr=[low, high], marker="o", capsize=3, label=labels[mode])
    ax.axhline(90, color="grey", ls=":", lw=1)
    if band:
        ax.axvspan(*band, color="grey", alpha=0.2, lw=0, label="policies' end-point error (open_loop_error.py)")
    ax.set_xlabel("median xy error of the believed needle position [mm]")
    ax.set_ylabel("reach success [%]")
    ax.set_ylim(0, 105)
    ax.set_title(f"scripted expert on needle_reach, {episodes} episodes per point", fontsize=10)
    ax.legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--sigmas-mm", type=float, nargs="+", default=[0.0, 1.0, 2.0, 3.0, 4.0, 5.0],
                   help="per-axis std of the xy localization error [mm]")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seed", type=int, default=1000, help="first episode seed (the evaluation's)")
    p.add_argument("--s", type=int, default=10, help="steps between redraws of the error (a replan)")
    p.add_argument("--modes", nargs="+", choices=MODES, default=list(MODES),
                   help="replan: a new error every --s steps; persistent: one error per episode")
    p.add_argument("--json", default=None, help="also write the results here")
    p.add_argument("--plot", default=None, help="a PNG of reach rate against the median error")
    p.add_argument("--band-mm", type=float, nargs=2, default=None, metavar=("LOW", "HIGH"),
                   help="shade this range of median errors on the plot (e.g. what checkpoints measure)")
    p.add_argument("--checkpoint", default=None,
                   help="instead of drawn errors: the error of this image policy's localization head, read every --s steps")
    p.add_argument("--cameras", nargs="*", default=[], help="with --checkpoint: the views whose estimates are averaged (default all)")
    args = p.parse_args(argv)
    if args.episodes < 1:
        p.error(f"--episodes must be >= 1, got {args.episodes}")
    if args.s < 1:
        p.error(f"--s must be >= 1, got {args.s}")
    torch.set_num_threads(1)
    if args.checkpoint:
        return run_head(args)
    bad = [v for v in args.sigmas_mm if not v >= 0]
    if bad:
        p.error(f"--sigmas-mm must be >= 0, got {bad}")
    from tqdm import tqdm

    results: dict[str, list[dict]] = {}
    for mode in args.modes:
        rows = results[mode] = []
        for sigma in args.sigmas_mm:
            episodes = [episode(args.seed + i, sigma / 1000.0, args.s, mode == "persistent")
                        for i in tqdm(range(args.episodes), desc=f"{mode}, sigma {sigma:g} mm", leave=False)]
            hits = sum(e["reached"] for e in episodes)
            row = {"sigma_mm": sigma, "median_error_mm": sigma * MEDIAN_RADIUS, "episodes": args.episodes,
                   "reached": hits, "reach_rate": hits / args.episodes, "ci": list(wilson_interval(hits, args.episodes)),
                   "mean_steps": float(np.mean([e["steps"] for e in episodes]))}
            rows.append(row)
            print(f"{mode:10s} sigma {sigma:4.1f} mm (median error {row['median_error_mm']:4.1f} mm): reached "
                  f"{hits:3d}/{args.episodes} = {row['reach_rate']:4.0%} [{row['ci'][0]:.0%}, {row['ci'][1]:.0%}], "
                  f"mean {row['mean_steps']:.0f} steps", flush=True)
    summary = {"s": args.s, "seed": args.seed, "results": results}
    if args.json:
        write_text_atomic(args.json, json.dumps(summary, indent=1))
    if args.plot:
        plot(results, args.plot, args.s, args.episodes, args.band_mm)
        print(f"plot: {args.plot}")
    return summary


if __name__ == "__main__":
    main()
