"""Soak test of the deformable tissue simulation: many random-action episodes, no explosion.

    python benchmarks/soak_tissue.py                        # 1000 episodes over the tissue tasks
    python benchmarks/soak_tissue.py --episodes 40 --steps 60 --workers 2 --out soak.json

Each episode resets a tissue task env with its own seed and sends uniformly random actions
(TCP targets anywhere in the action box, random orientations and jaw openings; the env's
safety layer limits what reaches the arms, as for any policy) without rendering, with the
evaluation disturbances on. After every step it checks that the whole simulated state is
finite and bounded: every membrane node within ``MAX_DEFORMATION`` of its rest position, the
lesion inside the scene, no NaN/inf anywhere in the observation. A failure records the task,
seed and step. Prints a summary and, with --out, writes it as JSON (atomically).
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import yaml

from tdhd_rl._io import write_text_atomic

CONF = Path(__file__).resolve().parents[1] / "conf"
TASKS = ("tissue_reach", "tissue_lift", "tissue_resection")
MAX_DEFORMATION = 0.08  #: [m] a node farther than this from its rest position is an explosion
SCENE_BOUND = 0.5  #: [m] the lesion must stay within this box around the origin


def check(env) -> str | None:
    """Why the env's state is broken, or None."""
    scene = env.scene
    nodes = scene.membrane_nodes()
    if not np.isfinite(nodes).all():
        return "non-finite membrane node"
    deformation = float(np.linalg.norm(nodes - scene.rest_nodes, axis=1).max())
    if deformation > MAX_DEFORMATION:
        return f"membrane deformation {deformation:.3f} m"
    pos, quat = scene.lesion_pose()
    if not (np.isfinite(pos).all() and np.isfinite(quat).all()):
        return "non-finite lesion pose"
    if np.abs(pos).max() > SCENE_BOUND:
        return f"lesion left the scene at {pos.round(3).tolist()}"
    return None


def soak_episode(job: tuple) -> dict:
    """One random-action episode (worker side)."""
    import torch

    from tdhd_rl import keys
    from tdhd_rl.envs import make_env

    task, seed, steps, disturbances = job
    torch.set_num_threads(1)
    env = make_env(task, seed=seed, disturbances=disturbances)
    rng = np.random.default_rng(seed)
    low, high = env.action_spec.space.low.numpy(), env.action_spec.space.high.numpy()
    result = {"task": task, "seed": seed, "steps": 0, "failure": None}
    try:
        td = env.reset()
        for step in range(steps):
            td["action"] = torch.as_tensor(rng.uniform(low, high), dtype=torch.float32)
            td[keys.RENDER] = torch.tensor(False)
            out = env.step(td)
            result["steps"] = step + 1
            state = out["next", keys.STATE]
            why = check(env) or (None if bool(torch.isfinite(state).all()) else "non-finite proprioception")
            if why:
                result["failure"] = f"step {step}: {why}"
                break
            if bool(out["next", keys.DONE]):
                td = env.reset()
            else:
                td = env.step_mdp(out)
        result["max_deformation"] = float(np.linalg.norm(env.scene.membrane_nodes() - env.scene.rest_nodes, axis=1).max())
    except Exception as err:  # noqa: BLE001 - a crash is a soak failure, reported with its seed
        result["failure"] = f"{type(err).__name__}: {err}"
    finally:
        env.close()
    return result


def soak(episodes: int, steps: int, *, tasks=TASKS, first_seed: int = 0, workers: int = 1,
         disturbances: dict | None = None, progress: bool = True) -> dict:
    jobs = [(tasks[i % len(tasks)], first_seed + i, steps, disturbances) for i in range(episodes)]
    start = time.perf_counter()
    results = []
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(jobs), desc="soak", unit="episode")
    def record(r):
        results.append(r)
        if progress:
            if r["failure"]:  # reported as it happens, so an interrupted soak still tells
                bar.write(f"FAILED {r['task']} seed {r['seed']}: {r['failure']}")
            bar.update()

    if workers == 1:
        for job in jobs:
            record(soak_episode(job))
    else:
        with mp.get_context("spawn").Pool(workers) as pool:
            for r in pool.imap_unordered(soak_episode, jobs):
                record(r)
    if progress:
        bar.close()
    failures = [r for r in results if r["failure"]]
    return {
        "episodes": episodes,
        "steps_per_episode": steps,
        "control_steps": sum(r["steps"] for r in results),
        "failures": failures,
        "max_deformation": max(r.get("max_deformation", 0.0) for r in results),
        "seconds": time.perf_counter() - start,
    }


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--steps", type=int, default=100, help="control steps per episode")
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--disturbances", choices=["none", "eval"], default="eval")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    if args.episodes < 1 or args.steps < 1 or args.workers < 1:
        parser.error(f"--episodes, --steps and --workers must be positive, got {args.episodes}, {args.steps}, {args.workers}")
    disturbances = yaml.safe_load((CONF / "disturbances" / "eval.yaml").read_text()) if args.disturbances == "eval" else None
    print(f"command: {' '.join([Path(sys.argv[0]).name, *(argv if argv is not None else sys.argv[1:])])}")
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cpus, {args.workers} workers")
    summary = soak(args.episodes, args.steps, first_seed=args.first_seed, workers=args.workers, disturbances=disturbances)
    summary["command"] = " ".join(sys.argv if argv is None else ["soak_tissue.py", *argv])
    print(f"{summary['episodes']} episodes, {summary['control_steps']} control steps in {summary['seconds']:.0f} s; "
          f"largest membrane deformation {summary['max_deformation'] * 1000:.1f} mm; failures: {len(summary['failures'])}")
    for f in summary["failures"]:
        print(f"  {f['task']} seed {f['seed']}: {f['failure']}")
    if args.out:
        write_text_atomic(args.out, json.dumps(summary, indent=2))
    return summary


if __name__ == "__main__":
    summary = main()
    sys.exit(1 if summary["failures"] else 0)
