"""Success rate of the scripted experts per task over many seeds.

    python benchmarks/expert_success.py --seeds 100                      # evaluation randomization
    python benchmarks/expert_success.py --seeds 100 --disturbances eval  # plus conf/disturbances/eval.yaml
    python benchmarks/expert_success.py --tasks needle_pick --seeds 20 --out results.json

Cameras are not rendered (the experts read privileged state), so this measures the task logic
and physics only. Prints a table and, with --out, writes the numbers as JSON (atomically).
"""
from __future__ import annotations

import argparse
import json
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


def run_task(name: str, seeds: range, disturbances: dict | None) -> dict:
    successes, steps, stage_hits = 0, [], {}
    failures = []
    start = time.perf_counter()
    for seed in tqdm(seeds, desc=name, leave=False):
        env = make_env(name, privileged=True, seed=seed, disturbances=disturbances)
        expert = make_expert(env)

        def policy(td):
            td = expert(td)  # noqa: B023 (used right away, in this iteration)
            td.set(keys.RENDER, torch.tensor(False))
            return td

        rollout = env.rollout(env.max_steps, policy)
        for stage in env.stages:
            stage_hits[stage] = stage_hits.get(stage, 0) + int(rollout["next", keys.SUCCESS, stage].any())
        ok = bool(rollout["next", keys.SUCCESS, env.stages[-1]].any())
        successes += ok
        steps.append(rollout.shape[0])
        if not ok:
            failures.append(seed)
        env.close()
    n = len(seeds)
    return {
        "task": name,
        "episodes": n,
        "success_rate": successes / n,
        "stage_success_rate": {s: v / n for s, v in stage_hits.items()},
        "mean_steps": sum(steps) / n,
        "failed_seeds": failures,
        "seconds": time.perf_counter() - start,
    }


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=["needle_reach", "needle_pick", "needle_regrasp", "needle"], choices=sorted(TASKS))
    parser.add_argument("--seeds", type=int, default=100)
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--disturbances", choices=["none", "eval"], default="none")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    disturbances = None
    if args.disturbances == "eval":
        disturbances = yaml.safe_load((CONF / "disturbances" / "eval.yaml").read_text())
    print(f"command: {' '.join([Path(sys.argv[0]).name, *(argv if argv is not None else sys.argv[1:])])}")
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cpus, torch threads 1")
    print(f"disturbances: {disturbances or 'none'}")
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    results = [run_task(name, seeds, disturbances) for name in args.tasks]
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
