"""Episodes per second of ``tdhd_rl.evaluate``: this checkout against an older revision, in one run.

    python benchmarks/eval_throughput.py --baseline 11e4af1 [--episodes 8] [--rounds 3] [--strategy tdhd_pi0_needle]

Each round runs ``python -m tdhd_rl.evaluate checkpoint=<ckpt> strategy=<s> episodes=<n>
video.episodes=0`` once with this checkout's ``tdhd_rl`` and once with the baseline's (a ``git
worktree``, see ``benchmarks/revisions.py``), alternating which goes first, and times each whole
command (process start, env construction, rollouts, reports: what a user waits for). Prints the
median episodes/s of both, their ratio, and the env steps/s the runs' ``episodes.csv`` imply (a
policy that fails more runs longer episodes: steps/s compares the loops on equal terms). The same
checkpoint, seeds and config go to both; only the code differs. Target: >= 2x.
"""
from __future__ import annotations

import argparse
import csv
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from revisions import REPO, checkout, resolve  # noqa: E402

TARGET = 2.0  #: episodes/s now / before


def run_once(tree: Path, args, out: Path) -> dict:
    argv = [sys.executable, "-m", "tdhd_rl.evaluate", f"checkpoint={(REPO / args.checkpoint).resolve()}",
            f"strategy={args.strategy}", f"episodes={args.episodes}", f"env={args.env}", "video.episodes=0",
            f"threads={args.threads}", f"hydra.run.dir={out}"]
    env = dict(os.environ, PYTHONPATH=str(tree), HYDRA_FULL_ERROR="1")
    t0 = time.perf_counter()
    proc = subprocess.run(argv, cwd=str(tree), env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        sys.stderr.write(proc.stderr[-4000:])
        raise SystemExit(f"evaluate failed in {tree} (exit {proc.returncode})")
    with open(out / "episodes.csv") as f:
        rows = list(csv.DictReader(f))
    steps = sum(int(r["steps"]) for r in rows)
    return {"wall": wall, "episodes": len(rows), "steps": steps, "episodes_s": len(rows) / wall, "steps_s": steps / wall}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--baseline", required=True, metavar="REV", help="git revision to compare with")
    ap.add_argument("--checkpoint", default="checkpoints/pi0_needle.pt")
    ap.add_argument("--strategy", default="tdhd_pi0_needle")
    ap.add_argument("--env", default="needle")
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    trees = {"now": REPO, args.baseline: checkout(args.baseline)}
    print("eval_throughput: " + " ".join([sys.executable, *sys.argv]))
    print(f"machine: {platform.machine()} {platform.processor() or ''}, {os.cpu_count()} cpus, python {platform.python_version()}")
    print(f"{args.env}, {args.checkpoint}, strategy {args.strategy}, {args.episodes} episodes per run, "
          f"{args.threads} threads, baseline {args.baseline} = {resolve(args.baseline)[:12]}")
    runs = {k: [] for k in trees}
    with tempfile.TemporaryDirectory(prefix="eval_throughput_") as tmp:
        for r in range(args.rounds):
            order = list(trees.items()) if r % 2 == 0 else list(reversed(trees.items()))
            for name, tree in order:
                res = run_once(tree, args, Path(tmp) / f"{r}_{'now' if name == 'now' else 'base'}")
                runs[name].append(res)
                print(f"  round {r + 1} {name:>10s}: {res['wall']:6.1f} s, {res['episodes']} episodes, "
                      f"{res['steps']} env steps -> {res['episodes_s']:.3f} episodes/s, {res['steps_s']:.1f} steps/s",
                      flush=True)
    med = {k: {m: statistics.median(x[m] for x in v) for m in ("episodes_s", "steps_s")} for k, v in runs.items()}
    ratio = [a["episodes_s"] / b["episodes_s"] for a, b in zip(runs["now"], runs[args.baseline])]
    ratio_steps = [a["steps_s"] / b["steps_s"] for a, b in zip(runs["now"], runs[args.baseline])]
    r, rs = statistics.median(ratio), statistics.median(ratio_steps)
    print(f"median episodes/s: now {med['now']['episodes_s']:.3f}, {args.baseline} {med[args.baseline]['episodes_s']:.3f}")
    print(f"now / {args.baseline}: {r:.2f}x episodes/s (median of per-round ratios), {rs:.2f}x env steps/s; "
          f"target >= {TARGET:.0f}x episodes/s: {'OK' if r >= TARGET else 'MISSED'}")
    return {"ratio": r, "ratio_steps": rs, **med}


if __name__ == "__main__":
    main()
