"""Single-process speed of the PyBullet surgical env: control steps/s with and without
rendering, the cost of one three-view observation, and where a control step's time goes.

    python benchmarks/env_speed.py [--task needle] [--steps 300] [--image-size 128 128] [--repeats 3]
    python benchmarks/env_speed.py --task needle --baseline 11e4af1 --rounds 5
    python benchmarks/env_speed.py --task needle --observation image state --image-size 64 64 --steps 100
    python benchmarks/env_speed.py --task needle --steps 30 --bullet-profile 400   # inside PyBullet's step

``--observation MODE [MODE ...]`` compares observation modes (``image``, ``state``,
``image+state``; docs/envs.md, "Observation modes") in one run: control steps/s with an
observation at every step, and whole expert episodes (reset + steps to the end) with an
observation at every step and at every ``--every``-th step (a chunk executor's pattern), with
each mode's ratio to the first.

``--baseline REV`` measures only the no-render rate, of this checkout and of the commit ``REV``
(a ``git worktree``, see ``benchmarks/revisions.py``), alternating one subprocess of each per
round, and prints both medians and their ratio, of wall-clock and of process CPU time (which
other processes' load on a shared machine does not inflate): the speed-up measured in one run.

Everything runs in this one process, torch pinned to one thread. The env is driven by the
scripted expert (``make_env(task, privileged=True)``); only ``env.step`` calls are timed (the
expert's own time and resets are excluded; resets are timed separately). Episode-ending steps
always render (the env renders on reset and episode end whatever the flag says), so they are
left out of the no-render rate and counted in the table. Medians over ``--repeats``.
Targets (printed next to the results, not asserted): >= 300 control steps/s without rendering
on one core, >= 40 three-view observations/s at 128x128.
"""
from __future__ import annotations

import argparse
import os
import platform
import shlex
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

TARGET_STEPS_NO_RENDER = 300.0  #: control steps/s without rendering, one core
TARGET_OBS_128 = 40.0  #: three-view observations/s at 128x128
DEFAULT_SIZE = (64, 64)  #: the env's default image size
LARGE_SIZE = (480, 640)


def cpu_name() -> str:
    name = platform.processor()
    if not name or name in ("x86_64", "aarch64", "arm", "i386"):
        try:
            with open("/proc/cpuinfo") as f:
                for line in f:
                    if line.lower().startswith(("model name", "hardware")):
                        return f"{name or platform.machine()} ({line.split(':', 1)[1].strip()})"
        except OSError:
            pass
    return name or platform.machine()


def drive(env, expert, n_steps: int, render: bool, timers: dict | None = None) -> dict:
    """``n_steps`` expert-driven ``env.step`` calls; returns timing of the step calls only.

    With ``render=False`` the ``"render_observation"`` flag is set False before every step.
    Episode-ending steps (which render anyway) are timed apart; resets are timed apart.
    ``cpu_steps``: the process CPU time of the same step calls (what a loaded machine's waiting
    does not inflate).
    """
    from torchrl.envs.utils import step_mdp

    from tdhd_rl import keys

    t_reset = []
    t0 = time.perf_counter()
    td = env.reset()
    t_reset.append(time.perf_counter() - t0)
    t_steps, t_end, cpu_steps = [], [], []
    renders0 = env.render_count
    for _ in range(n_steps):
        td = expert(td)
        td.set(keys.RENDER, torch.tensor(bool(render)))
        c0, t0 = time.process_time(), time.perf_counter()
        out = env.step(td)
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
        done = bool(out.get(("next", keys.DONE)))
        (t_end if done else t_steps).append(dt)
        if not done:
            cpu_steps.append(dc)
        td = step_mdp(out)
        if done:
            t0 = time.perf_counter()
            td = env.reset()
            t_reset.append(time.perf_counter() - t0)
    return {
        "steps": t_steps,
        "cpu_steps": cpu_steps,
        "end_steps": t_end,
        "resets": t_reset,
        "renders": env.render_count - renders0,
    }


class _Timed:
    """Wrap a bound method of ``obj``: while ``state["on"]``, its calls' time adds to ``acc[name]``."""

    def __init__(self, obj, attr: str, name: str, acc: dict, state: dict):
        self.obj, self.attr, self.orig = obj, attr, getattr(obj, attr)
        acc.setdefault(name, 0.0)
        orig = self.orig

        def wrapped(*a, **k):
            if not state["on"]:
                return orig(*a, **k)
            t0 = time.perf_counter()
            try:
                return orig(*a, **k)
            finally:
                acc[name] += time.perf_counter() - t0

        setattr(obj, attr, wrapped)

    def undo(self):
        delattr(self.obj, self.attr)  # drop the instance attribute: the class method shows again


def step_breakdown(env, expert, n_steps: int) -> tuple[dict, int]:
    """Mean ms per control step (no rendering) spent in each part of ``env.step``.

    Only ``env.step`` calls that do not end an episode count (resets and the rendering
    episode-end steps are left out)."""
    from torchrl.envs.utils import step_mdp

    from tdhd_rl import keys

    acc, state = {}, {"on": False}
    scene = env.scene
    wraps = [
        _Timed(scene, "safety_filter", "safety_filter (x2 arms)", acc, state),
        _Timed(scene, "set_target", "set_target: IK + motor commands (x2 arms)", acc, state),
        _Timed(scene, "step_physics", f"step_physics: {scene.cfg.substeps} substeps + grasp model", acc, state),
        _Timed(env, "_observation", "observation build (state, privileged)", acc, state),
    ]
    total, n = 0.0, 0
    try:
        td = env.reset()
        for _ in range(n_steps):
            td = expert(td)
            td.set(keys.RENDER, torch.tensor(False))
            before = dict(acc)
            state["on"] = True
            t0 = time.perf_counter()
            out = env.step(td)
            dt = time.perf_counter() - t0
            state["on"] = False
            if bool(out.get(("next", keys.DONE))):
                acc.update(before)  # an episode end renders: leave it out
                td = env.reset()
                continue
            total += dt
            n += 1
            td = step_mdp(out)
    finally:
        for w in wraps:
            w.undo()
    out = {k: 1e3 * v / n for k, v in acc.items()}
    out["env.step total (incl. torchrl overhead)"] = 1e3 * total / n
    return out, n


def render_cost(env, repeats: int, n_obs: int) -> dict:
    """Median ms of one three-view observation (exterior with depth) and per camera."""
    from tdhd_rl import keys

    scene = env.scene
    totals, per_cam = [], {cam: [] for cam in keys.CAMERAS}
    for cam in keys.CAMERAS:  # warm up (first call builds the renderer's buffers)
        scene.render(cam, depth=cam == keys.EXTERIOR)
    for _ in range(repeats):
        cam_t = {cam: 0.0 for cam in keys.CAMERAS}
        t0 = time.perf_counter()
        for _ in range(n_obs):
            for cam in keys.CAMERAS:
                t1 = time.perf_counter()
                scene.render(cam, depth=cam == keys.EXTERIOR)
                cam_t[cam] += time.perf_counter() - t1
        totals.append((time.perf_counter() - t0) / n_obs)
        for cam in keys.CAMERAS:
            per_cam[cam].append(cam_t[cam] / n_obs)
    ms = 1e3 * statistics.median(totals)
    return {"ms": ms, "obs_s": 1e3 / ms, "per_cam_ms": {c: 1e3 * statistics.median(v) for c, v in per_cam.items()}}


def _version(dist: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(dist)
    except PackageNotFoundError:
        return "?"


def rate(times: list[float]) -> float:
    return len(times) / sum(times) if times else float("nan")


def rate_only(args) -> dict:
    """One repeat's no-render control steps/s, printed as the JSON last line (``--rate-only``)."""
    import json

    torch.set_num_threads(1)
    from tdhd_rl.envs import make_env, make_expert

    env = make_env(args.task, privileged=True, seed=args.seed)
    expert = make_expert(env)
    res = drive(env, expert, args.steps, render=False)
    env.close()
    out = {"steps_s": rate(res["steps"]), "cpu_steps_s": rate(res["cpu_steps"]), "steps": len(res["steps"])}
    print(json.dumps(out))
    return out


def episode_time(env, expert, every: int) -> tuple[float, int]:
    """Seconds of ``env.reset`` and ``env.step`` calls of one expert episode (to its end), with
    an observation asked for at every ``every``-th step; and the episode's steps."""
    from torchrl.envs.utils import step_mdp

    from tdhd_rl import keys

    t0 = time.perf_counter()
    td = env.reset()
    total = time.perf_counter() - t0
    for i in range(env.max_steps):
        td = expert(td)
        td.set(keys.RENDER, torch.tensor((i + 1) % every == 0))
        t0 = time.perf_counter()
        out = env.step(td)
        total += time.perf_counter() - t0
        if bool(out.get(("next", keys.DONE))):
            return total, i + 1
        td = step_mdp(out)
    return total, env.max_steps


def observation_compare(args) -> dict:
    """``--observation``: steps/s and episode times of each observation mode, in one run."""
    torch.set_num_threads(1)
    from tdhd_rl.envs import make_env, make_expert

    size = tuple(args.image_size)
    print("env_speed: " + " ".join(shlex.quote(a) for a in [sys.executable, *sys.argv]))
    print(f"machine: processor={cpu_name()!r} os.cpu_count()={os.cpu_count()} python {platform.python_version()}")
    print(f"task {args.task} @ {size[0]}x{size[1]}, seed {args.seed}, torch 1 thread; only env.reset / env.step are timed; "
          f"medians over {args.repeats} repeats of {args.steps} steps and over {args.episodes} episodes\n")
    results = {}
    for mode in args.observation:
        env = make_env(args.task, privileged=True, seed=args.seed, image_size=size, observation=mode)
        expert = make_expert(env)
        rates = []
        for r in range(args.repeats):
            env.set_seed(args.seed + r)
            res = drive(env, expert, args.steps, render=True)
            rates.append(rate(res["steps"] + res["end_steps"]))
        every_step, chunked, lengths = [], [], []
        for e in range(args.episodes):
            for every, out in ((1, every_step), (args.every, chunked)):
                env.set_seed(args.seed + 100 + e)  # the same episode for both patterns (and every mode)
                seconds, steps = episode_time(env, expert, every)
                out.append(seconds)
            lengths.append(steps)
        results[mode] = {"steps_s": statistics.median(rates), "episode_s": statistics.median(every_step),
                         "episode_chunked_s": statistics.median(chunked), "episode_steps": statistics.median(lengths),
                         "renders": env.render_count}
        env.close()
    first = args.observation[0]
    print(f"  {'mode':12s} {'steps/s':>9s} {'ms/step':>8s}   {'episode s':>9s} {'(obs every step)':16s}   "
          f"{'episode s':>9s} (obs every {args.every}th)   steps/episode")
    for mode, r in results.items():
        print(f"  {mode:12s} {r['steps_s']:9.1f} {1e3 / r['steps_s']:8.2f}   {r['episode_s']:9.3f} {'':16s}   "
              f"{r['episode_chunked_s']:9.3f} {'':18s}   {r['episode_steps']:.0f}")
    for mode, r in results.items():
        if mode == first:
            continue
        base = results[first]
        print(f"  {mode} vs {first}: steps/s x{r['steps_s'] / base['steps_s']:.2f}; episode time "
              f"/{base['episode_s'] / r['episode_s']:.2f} (observation every step), "
              f"/{base['episode_chunked_s'] / r['episode_chunked_s']:.2f} (every {args.every}th step)")
    return results


def compare(args) -> dict:
    """``--baseline``: the no-render rate of this checkout and of ``args.baseline``, interleaved."""
    from revisions import REPO, checkout, resolve

    trees = {"now": REPO, args.baseline: checkout(args.baseline)}
    cmd = [sys.executable, str(Path(__file__).resolve()), "--rate-only", "--task", args.task,
           "--steps", str(args.steps), "--seed", str(args.seed)]
    print("env_speed: " + " ".join(shlex.quote(a) for a in [sys.executable, *sys.argv]))
    print(f"machine: processor={cpu_name()!r} os.cpu_count()={os.cpu_count()} python {platform.python_version()}")
    print(f"task {args.task}: no-render control steps/s of this checkout ({_head()}) and of {args.baseline} "
          f"({resolve(args.baseline)[:12]}), {args.rounds} alternating rounds of one subprocess each, "
          f"{args.steps} expert-driven env.step calls per subprocess")
    from revisions import run_json

    rates = {k: [] for k in trees}
    cpu = {k: [] for k in trees}
    for r in range(args.rounds):
        for name, tree in (trees.items() if r % 2 == 0 else reversed(list(trees.items()))):
            res = run_json(tree, cmd)
            rates[name].append(res["steps_s"])
            cpu[name].append(res["cpu_steps_s"])
        print(f"  round {r + 1}: " + "  ".join(f"{k} {rates[k][-1]:.1f} (CPU time: {cpu[k][-1]:.1f})" for k in trees), flush=True)
    med = {k: statistics.median(v) for k, v in rates.items()}
    med_cpu = {k: statistics.median(v) for k, v in cpu.items()}
    ratios = [a / b for a, b in zip(rates["now"], rates[args.baseline])]
    cpu_ratios = [a / b for a, b in zip(cpu["now"], cpu[args.baseline])]
    print(f"median steps/s (wall clock): now {med['now']:.1f}, {args.baseline} {med[args.baseline]:.1f}; "
          f"now / {args.baseline} = {med['now'] / med[args.baseline]:.2f}x (median of per-round ratios "
          f"{statistics.median(ratios):.2f}x)")
    print(f"median steps/s of CPU time: now {med_cpu['now']:.1f}, {args.baseline} {med_cpu[args.baseline]:.1f}; "
          f"now / {args.baseline} = {med_cpu['now'] / med_cpu[args.baseline]:.2f}x (median of per-round ratios "
          f"{statistics.median(cpu_ratios):.2f}x); on a machine with more runnable processes than cores the "
          f"CPU-time ratio is the one the others' load does not distort")
    return {"now": med["now"], "baseline": med[args.baseline], "ratio": statistics.median(ratios),
            "cpu_ratio": statistics.median(cpu_ratios)}


def bullet_profile(args) -> dict:
    """``--bullet-profile N``: where PyBullet's own time goes in ``N`` physics substeps, from its
    profile timings (``STATE_LOGGING_PROFILE_TIMINGS``), after ``--steps`` expert-driven control
    steps into an episode of ``--task`` (the needle is on the pad, the jaws approaching it)."""
    import collections
    import json
    import re
    import tempfile

    import pybullet

    from tdhd_rl import keys
    from tdhd_rl.envs import make_env, make_expert

    torch.set_num_threads(1)
    env = make_env(args.task, privileged=True, seed=args.seed)
    expert = make_expert(env)
    td = env.reset()
    for _ in range(args.steps):
        td = expert(td)
        td.set(keys.RENDER, torch.tensor(False))
        td = env.step(td)["next"]
        if bool(td[keys.DONE]):
            raise SystemExit(f"--steps {args.steps}: the episode ended first; use fewer steps")
    client, n = env.scene.client, args.bullet_profile
    with tempfile.TemporaryDirectory() as tmp:
        log = client.startStateLogging(pybullet.STATE_LOGGING_PROFILE_TIMINGS, f"{tmp}/timings.json")
        for _ in range(n):
            client.stepSimulation()
        client.stopStateLogging(log)
        (path,) = Path(tmp).glob("timings.json*")  # PyBullet appends the thread: timings.json_0.json
        events = json.loads(path.read_text())["traceEvents"]
    begin, total, calls = {}, collections.Counter(), collections.Counter()
    for e in events:  # "B"/"E" pairs, each name numbered by its occurrence
        if e["ph"] == "B":
            begin[e["name"]] = e["ts"]
        elif e["ph"] == "E" and e["name"] in begin:
            name = re.sub(r"\d+$", "", e["name"])
            total[name] += e["ts"] - begin.pop(e["name"])
            calls[name] += 1
    step = total["internalSingleStepSimulation"]
    # the scene's bodies by the attribute that holds them (needle, phantom, table, ...; the arms by side)
    names = {}
    for k, v in vars(env.scene).items():
        if type(v) is int:
            names.setdefault(v, k)  # the first name of a body (the needle before its alias "graspable")
    names.update({arm["body"]: f"{side} arm" for side, arm in env.scene.arms.items()})
    body = lambda i: names.get(i, f"body {i}")  # noqa: E731
    pairs = collections.Counter(tuple(sorted((body(cp[1]), body(cp[2])))) for cp in client.getContactPoints())
    print(f"task {args.task}, seed {args.seed}, after {args.steps} control steps: PyBullet profile of {n} stepSimulation calls")
    print("contact points now: " + (", ".join(f"{a} - {b}: {k}" for (a, b), k in pairs.most_common()) or "none"))
    print(f"{'us per substep':>15} {'share':>6} {'calls':>6}  section")
    for name, t in total.most_common(16):
        print(f"{t / n:15.1f} {t / step:6.0%} {calls[name] / n:6.1f}  {name}")
    return {name: t / n for name, t in total.items()}


def _head() -> str:
    import subprocess

    try:
        sha = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                             cwd=Path(__file__).parent).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                               text=True, cwd=Path(__file__).parent).stdout.strip()
        return f"{sha}{' + uncommitted changes' if dirty else ''}"
    except OSError:
        return "?"


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", default="needle")
    ap.add_argument("--steps", type=int, default=300, help="env.step calls per repeat")
    ap.add_argument("--image-size", type=int, nargs=2, default=(128, 128), metavar=("H", "W"))
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--render-obs", type=int, default=20, help="observations per repeat (64/128 px)")
    ap.add_argument("--large-obs", type=int, default=2, help="observations per repeat at 480x640")
    ap.add_argument("--large-repeats", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--baseline", metavar="REV", help="compare the no-render rate with this git revision's")
    ap.add_argument("--rounds", type=int, default=5, help="with --baseline: subprocesses of each revision")
    ap.add_argument("--rate-only", action="store_true", help="print the no-render rate of one repeat as JSON")
    ap.add_argument("--observation", nargs="+", metavar="MODE",
                    help="compare these observation modes (image, state, image+state): steps/s and episode times")
    ap.add_argument("--episodes", type=int, default=3, help="with --observation: expert episodes timed per mode")
    ap.add_argument("--every", type=int, default=10, help="with --observation: an observation every n-th step")
    ap.add_argument("--bullet-profile", type=int, metavar="N", default=0,
                    help="PyBullet's own time per section over N physics substeps (after --steps control steps)")
    args = ap.parse_args(argv)
    if args.bullet_profile:
        return bullet_profile(args)
    if args.rate_only:
        return rate_only(args)
    if args.observation:
        return observation_compare(args)
    if args.baseline:
        return compare(args)
    wall0 = time.perf_counter()

    torch.set_num_threads(1)
    import pybullet

    from tdhd_rl.envs import make_env, make_expert

    size = tuple(args.image_size)
    print("env_speed: " + " ".join(shlex.quote(a) for a in [sys.executable, *sys.argv]))
    print(f"machine: processor={cpu_name()!r} os.cpu_count()={os.cpu_count()} "
          f"python {platform.python_version()} on {platform.system()} {platform.release()}")
    print(f"versions: pybullet {_version('pybullet')} (API {pybullet.getAPIVersion()}), torch {torch.__version__}, "
          f"torchrl {_version('torchrl')}, numpy {np.__version__}")
    print(f"torch.set_num_threads(1) -> torch.get_num_threads() = {torch.get_num_threads()}; "
          f"PyBullet DIRECT + ER_TINY_RENDERER (CPU, single-threaded)")
    print(f"task {args.task}, {args.steps} env.step calls x {args.repeats} repeats, expert-driven, "
          f"seed {args.seed}; only env.step is timed; medians over repeats\n")

    sizes = [size] if size == DEFAULT_SIZE else [size, DEFAULT_SIZE]
    envs = {s: make_env(args.task, privileged=True, seed=args.seed, image_size=s) for s in sizes}
    expert = make_expert(envs[size])

    # -- control steps/s ------------------------------------------------------------------------
    rows = []
    results = {}

    def run_mode(label, env, render):
        rates, ends, resets, renders, steps = [], [], [], [], []
        for r in range(args.repeats):
            env.set_seed(args.seed + r)
            res = drive(env, expert, args.steps, render)
            rates.append(rate(res["steps"]))
            ends += res["end_steps"]
            resets += res["resets"]
            renders.append(res["renders"])
            steps.append(len(res["steps"]))
        med = statistics.median(rates)
        results[label] = med
        rows.append((label, med, 1e3 / med, len(ends), 1e3 * statistics.median(ends) if ends else float("nan"),
                     1e3 * statistics.median(resets), statistics.median(renders)))
        return med

    no_render = run_mode("no render", envs[size], render=False)
    with_render = {}
    for s in sizes:
        with_render[s] = run_mode(f"3 views every step @ {s[0]}x{s[1]}", envs[s], render=True)

    print("control steps (env.step only; episode-end steps and resets timed apart)")
    print(f"  {'mode':34s} {'steps/s':>9s} {'ms/step':>8s} {'ends':>5s} {'ms/end':>7s} {'ms/reset':>8s} {'renders':>8s}")
    for label, sps, ms, n_end, ms_end, ms_reset, renders in rows:
        print(f"  {label:34s} {sps:9.1f} {ms:8.2f} {n_end:5d} {ms_end:7.2f} {ms_reset:8.2f} {renders:8.0f}")
    print("  (ends: episode-ending steps over all repeats, always rendered; renders: per repeat, median)")
    verdict = "OK" if no_render >= TARGET_STEPS_NO_RENDER else "BELOW TARGET"
    print(f"  target: >= {TARGET_STEPS_NO_RENDER:.0f} steps/s without rendering on one core -> "
          f"{no_render:.1f} steps/s: {verdict}\n")

    # -- step breakdown ---------------------------------------------------------------------------
    envs[size].set_seed(args.seed)
    parts, n_parts = step_breakdown(envs[size], expert, args.steps)
    print(f"one control step without rendering, mean ms per env.step (one repeat, {n_parts} steps; "
          f"timing wrappers add ~1 us per call)")
    total = parts.pop("env.step total (incl. torchrl overhead)")
    accounted = sum(parts.values())
    for k, v in parts.items():
        print(f"  {k:50s} {v:7.3f} ms  {100 * v / total:5.1f}%")
    print(f"  {'rest (success checks, torchrl specs/tensordict)':50s} {total - accounted:7.3f} ms  "
          f"{100 * (total - accounted) / total:5.1f}%")
    print(f"  {'env.step total':50s} {total:7.3f} ms\n")

    # -- render cost --------------------------------------------------------------------------------
    render_rows = []
    render_sizes = sorted({DEFAULT_SIZE, size, (128, 128)}, key=lambda s: s[0] * s[1])
    for s in [*render_sizes, LARGE_SIZE]:
        env = envs.get(s)
        own = env is None
        if own:
            env = make_env(args.task, privileged=True, seed=args.seed, image_size=s)
        # a mid-episode scene: reset then some expert steps (instruments over the pad)
        env.set_seed(args.seed)
        drive(env, make_expert(env), 60, render=False)
        large = s == LARGE_SIZE
        res = render_cost(env, args.large_repeats if large else args.repeats,
                          args.large_obs if large else args.render_obs)
        render_rows.append((s, res))
        results[f"obs {s[0]}x{s[1]}"] = res["obs_s"]
        if own:
            env.close()
    print("one three-view observation (scene.render x3, exterior with depth)")
    print(f"  {'size':>9s} {'ms/obs':>8s} {'obs/s':>7s}   {'exterior+depth':>14s} {'left_wrist':>10s} {'right_wrist':>11s} (ms)")
    for s, res in render_rows:
        c = res["per_cam_ms"]
        print(f"  {s[0]:>4d}x{s[1]:<4d} {res['ms']:8.2f} {res['obs_s']:7.1f}   {c['exterior']:14.2f} "
              f"{c['left_wrist']:10.2f} {c['right_wrist']:11.2f}")
    obs128 = results["obs 128x128"]
    verdict = "OK" if obs128 >= TARGET_OBS_128 else "BELOW TARGET"
    print(f"  target: >= {TARGET_OBS_128:.0f} three-view observations/s at 128x128 -> {obs128:.1f}/s: {verdict}\n")

    # -- ratios ---------------------------------------------------------------------------------------
    print("ratios")
    for s in sizes:
        print(f"  steps/s no render / steps/s rendering @ {s[0]}x{s[1]}: {no_render / with_render[s]:.2f}x")
    step_ms = 1e3 / no_render
    for s, res in render_rows:
        print(f"  one observation @ {s[0]}x{s[1]} = {res['ms'] / step_ms:.2f} control steps (no render)")
    by = {s: r["ms"] for s, r in render_rows}
    if (128, 128) in by and DEFAULT_SIZE in by:
        print(f"  observation cost 128x128 / 64x64: {by[(128, 128)] / by[DEFAULT_SIZE]:.2f}x (pixels: 4x)")
    print(f"  observation cost 480x640 / 128x128: {by[LARGE_SIZE] / by[(128, 128)]:.2f}x (pixels: 18.75x)")
    print(f"\ntotal wall time {time.perf_counter() - wall0:.1f} s")
    for env in envs.values():
        env.close()
    return results


if __name__ == "__main__":
    main()
