"""Success rate of the scripted experts per task over many seeds.

    python benchmarks/expert_success.py --seeds 100                      # evaluation randomization
    python benchmarks/expert_success.py --seeds 100 --disturbances eval  # plus conf/disturbances/eval.yaml
    python benchmarks/expert_success.py --tasks needle_pick --seeds 20 --out results.json
    python benchmarks/expert_success.py --tasks tissue_reach tissue_lift tissue_resection tissue --workers 2

Cameras are not rendered (the experts read privileged state), so this measures the task logic
and physics only. Prints a table and, with --out, writes the numbers as JSON (atomically).
"""
from __future__ import annotations

import argparse
import functools
import json
import multiprocessing
import os
import platform
import sys
import time
from pathlib import Path

import torch
import yaml
from tqdm import tqdm

from tdhd_rl import keys
from tdhd_rl._io import write_text_atomic
from tdhd_rl.envs import TASKS, make_env, make_expert

CONF = Path(__file__).resolve().parents[1] / "conf"


def run_episode(name: str, seed: int, disturbances: dict | None) -> dict:
    """One expert episode of ``name`` with ``seed``: its stage successes and length."""
    torch.set_num_threads(1)
    env = make_env(name, privileged=True, seed=seed, disturbances=disturbances)
    expert = make_expert(env)

    def policy(td):
        td = expert(td)
        td.set(keys.RENDER, torch.tensor(False))
        return td

    rollout = env.rollout(env.max_steps, policy)
    out = {"seed": seed, "steps": rollout.shape[0],
           "stages": {stage: bool(rollout["next", keys.SUCCESS, stage].any()) for stage in env.stages}}
    out["success"] = out["stages"][env.stages[-1]]
    env.close()
    return out


def run_task(name: str, seeds: range, disturbances: dict | None, workers: int = 1) -> dict:
    start = time.perf_counter()
    run = functools.partial(run_episode, name, disturbances=disturbances)
    if workers > 1:
        with multiprocessing.get_context("spawn").Pool(workers) as pool:
            episodes = list(tqdm(pool.imap(run, seeds), total=len(seeds), desc=name, leave=False))
    else:
        episodes = [run(seed) for seed in tqdm(seeds, desc=name, leave=False)]
    n = len(seeds)
    stages = list(episodes[0]["stages"])
    return {
        "task": name,
        "episodes": n,
        "success_rate": sum(e["success"] for e in episodes) / n,
        "stage_success_rate": {s: sum(e["stages"][s] for e in episodes) / n for s in stages},
        "mean_steps": sum(e["steps"] for e in episodes) / n,
        "failed_seeds": [e["seed"] for e in episodes if not e["success"]],
        "seconds": time.perf_counter() - start,
    }


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=["needle_reach", "needle_pick", "needle_regrasp", "needle"], choices=sorted(TASKS))
    parser.add_argument("--seeds", type=int, default=100)
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--disturbances", choices=["none", "eval"], default="none")
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--workers", type=int, default=1, help="processes, one episode each at a time")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    disturbances = None
    if args.disturbances == "eval":
        disturbances = yaml.safe_load((CONF / "disturbances" / "eval.yaml").read_text())
    print(f"command: {' '.join([Path(sys.argv[0]).name, *(argv if argv is not None else sys.argv[1:])])}")
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cpus, torch threads 1, {args.workers} worker(s)")
    print(f"disturbances: {disturbances or 'none'}")
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    results = [run_task(name, seeds, disturbances, args.workers) for name in args.tasks]
    print(f"\n{'task':<16} {'episodes':>8} {'success':>8} {'mean steps':>10} {'s/episode':>9}  stages")
    for r in results:
        stages = ", ".join(f"{s} {v:.0%}" for s, v in r["stage_success_rate"].items())
        print(
            f"{r['task']:<16} {r['episodes']:>8} {r['success_rate']:>8.0%} {r['mean_steps']:>10.1f} "
            f"{r['seconds'] / r['episodes']:>9.2f}  {stages}"
        )
        if r["failed_seeds"]:
            print(f"{'':<16} failed seeds: {r['failed_seeds']}")
    if args.out is not None:
        write_text_atomic(args.out, json.dumps({"disturbances": disturbances, "results": results}, indent=2))
        print(f"wrote {args.out}")
    return results


if __name__ == "__main__":
    main()
