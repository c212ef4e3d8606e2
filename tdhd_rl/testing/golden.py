"""Recorded expert rollouts: a fingerprint of what the simulated tasks do.

:func:`expert_trajectory` runs the scripted expert on a task env with a fixed seed and returns
what the rollout produced (actions, proprioception, the whole privileged state, stage
successes, done flags, and a digest of the camera frames). ``tests/golden/expert_rollouts.npz``
holds these for every task; ``tests/test_golden_rollouts.py`` requires a fresh rollout to be
bit-identical to it, so a refactoring cannot change what users run. A change that is meant to
alter the simulation (physics, experts, placement) re-records the file with
``python -m tdhd_rl.testing.golden record tests/golden/expert_rollouts.npz`` and says why in its
commit; ``python -m tdhd_rl.testing.golden check tests/golden/expert_rollouts.npz`` compares.

Bit-identity holds across x86 CPUs only where the same code runs: numpy picks SIMD kernels by
the CPU at run time (AVX-512 kernels round some float64 operations differently from AVX2 ones,
by ~1e-13 m here), so this module's command line always runs with numpy's dispatch held at the
x86-64-v2 baseline (``NPY_DISABLE_CPU_FEATURES``), which every x86-64 machine in use has. That
is not enough: a recording made on a 2-core Intel Xeon (AVX-512) and checked on a 2-core AMD
EPYC (AVX2) with the same code differs from the first steps on (measured with the recording of
commit 11e4af1; torch's kernel choice is not the cause: ``ATEN_CPU_CAPABILITY=default`` gives
the same rollout). So a recording stores the CPU it was made on (:func:`machine`) and ``check``
on another CPU compares nothing and exits with :data:`NOT_COMPARABLE` (the test skips, saying
so); to guard a change on such a machine, record at the base commit first, then check.
"""
from __future__ import annotations

import argparse
import hashlib
import os
import sys

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from tdhd_rl import keys

__all__ = ["CASES", "NOT_COMPARABLE", "NUMPY_DISPATCH", "compare", "expert_trajectory", "machine", "record"]

#: numpy's run-time SIMD dispatch held at the x86-64-v2 baseline (see the module docstring)
NUMPY_DISPATCH = {"NPY_DISABLE_CPU_FEATURES": "X86_V3 X86_V4"}

#: ``check``'s exit status when the recording was made on another CPU (nothing compared)
NOT_COMPARABLE = 3
_MACHINE_KEY = "machine"  #: the recording's entry naming its CPU (case entries are "<case>/<array>")


def machine() -> str:
    """The CPU this process runs on, as recordings name it: vendor, family, model, model name
    and whether it has AVX-512 (``/proc/cpuinfo``; ``platform`` where there is none)."""
    import platform

    try:
        with open("/proc/cpuinfo") as f:
            info = dict(line.split(":", 1) for line in f.read().split("\n\n")[0].splitlines() if ":" in line)
    except OSError:
        return f"{platform.machine()} {platform.processor()}".strip()
    info = {k.strip(): v.strip() for k, v in info.items()}
    avx512 = "avx512" if "avx512f" in info.get("flags", "").split() else "no avx512"
    return (f"{info.get('vendor_id', '?')} family {info.get('cpu family', '?')} model {info.get('model', '?')} "
            f"{info.get('model name', '?')} ({avx512})")


#: (name, task, disturbances, seed): every task without disturbances, the suites also with the
#: evaluation disturbances (conf/disturbances/eval.yaml), which exercise slip, shift, noise,
#: latency and drift
CASES = tuple(
    [(task, task, None, 0) for task in (
        "needle_reach", "needle_pick", "needle_regrasp", "needle",
        "tissue_reach", "tissue_lift", "tissue_resection", "tissue",
    )]
    + [(f"{suite}_eval", suite, "eval", 1) for suite in ("needle", "tissue")]
)


class _NoRender(TensorDictModuleBase):
    """The expert, asking the env not to render between reset and the episode's end."""

    def __init__(self, expert):
        super().__init__()
        self.expert = expert
        self.in_keys, self.out_keys = expert.in_keys, [*expert.out_keys, keys.RENDER]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        td = self.expert(td)
        td.set(keys.RENDER, torch.tensor(False))
        return td


def _eval_disturbances() -> dict:
    from pathlib import Path

    from omegaconf import OmegaConf

    conf = Path(__file__).resolve().parents[2] / "conf" / "disturbances" / "eval.yaml"
    return dict(OmegaConf.load(conf))


def expert_trajectory(task: str, disturbances: str | None, seed: int) -> dict[str, np.ndarray]:
    """The scripted expert's rollout on ``task`` (to its end), as arrays."""
    from tdhd_rl.envs import make_env, make_expert

    env = make_env(task, privileged=True, seed=seed,
                   disturbances=_eval_disturbances() if disturbances == "eval" else None)
    try:
        td = env.rollout(env.max_steps, _NoRender(make_expert(env)))
    finally:
        env.close()
    nxt = td.get("next")
    frames = hashlib.sha256()
    for source in (td[0], nxt[-1]):  # the frames rendered at reset and at the episode's end
        for cam in keys.CAMERAS:
            frames.update(source.get((keys.OBSERVATION, "image", cam)).numpy().tobytes())
        frames.update(source.get((keys.OBSERVATION, "depth", keys.EXTERIOR)).numpy().tobytes())
    priv = nxt.get(keys.PRIVILEGED)
    out = {
        "action": td.get(keys.ACTION).numpy(),
        "state": nxt.get((keys.OBSERVATION, "state")).numpy(),
        "stage": nxt.get((keys.OBSERVATION, "stage")).numpy(),
        "success": torch.cat([nxt.get((keys.SUCCESS, s)) for s in env.stages], -1).numpy(),
        "safety": torch.cat([v for _, v in sorted(nxt.get(keys.SAFETY).items())], -1).numpy(),
        "done": torch.cat([nxt.get(k) for k in (keys.DONE, keys.TERMINATED, keys.TRUNCATED)], -1).numpy(),
        "frames_sha256": np.frombuffer(frames.digest(), dtype=np.uint8),
    }
    for name in sorted(priv.keys()):
        out[f"privileged.{name}"] = priv.get(name).numpy()
    return out


def record(cases=CASES) -> dict[str, np.ndarray]:
    """Every case's trajectory, flattened to ``<case>/<array>`` names (an ``np.savez`` dict)."""
    from tqdm import tqdm

    out = {_MACHINE_KEY: np.array(machine())}
    for name, task, disturbances, seed in tqdm(cases, desc="expert rollouts"):
        for k, v in expert_trajectory(task, disturbances, seed).items():
            out[f"{name}/{k}"] = v
    return out


def compare(fresh: dict[str, np.ndarray], recorded: dict[str, np.ndarray], name: str) -> list[str]:
    """What differs between two recordings of case ``name`` (empty: bit-identical)."""
    problems = []
    for key in sorted(set(fresh) ^ set(recorded)):
        problems.append(f"{name}/{key}: only in the {'fresh rollout' if key in fresh else 'recording'}")
    for key in sorted(set(fresh) & set(recorded)):
        got, want = fresh[key], recorded[key]
        if got.shape != want.shape:
            problems.append(f"{name}/{key}: shape {got.shape}, recorded {want.shape}")
        elif not np.array_equal(got, want):
            step = int(np.argwhere(got != want)[0][0]) if got.ndim else 0
            diff = "digest" if key == "frames_sha256" else np.abs(got.astype(np.float64) - want.astype(np.float64)).max()
            problems.append(f"{name}/{key}: differs from the recording from step {step} on (max |diff| {diff})")
    return problems


def _cases(names):
    unknown = sorted(set(names or ()) - {c[0] for c in CASES})
    if unknown:
        raise SystemExit(f"unknown case(s) {unknown}; choose from {[c[0] for c in CASES]}")
    return [c for c in CASES if not names or c[0] in names]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("command", choices=("record", "check"))
    ap.add_argument("path", help="the recording (.npz): tests/golden/expert_rollouts.npz")
    ap.add_argument("--cases", nargs="*", default=None, help="case names (default: all)")
    args = ap.parse_args(argv)
    if any(os.environ.get(k) != v for k, v in NUMPY_DISPATCH.items()):
        # numpy reads the variable at import: run again in a process that has it
        env = {**os.environ, **NUMPY_DISPATCH}
        argv = sys.argv[1:] if argv is None else list(argv)
        os.execve(sys.executable, [sys.executable, "-m", "tdhd_rl.testing.golden", *argv], env)
    cases = _cases(args.cases)
    if args.command == "record":
        from tdhd_rl._io import atomic_path

        with atomic_path(args.path) as tmp:
            with open(tmp, "wb") as f:
                np.savez_compressed(f, **record(cases))
        print(f"recorded {len(cases)} case(s) in {args.path}")
        return 0
    golden = np.load(args.path)
    recorded_on, here = (str(golden[_MACHINE_KEY]) if _MACHINE_KEY in golden.files else None), machine()
    if recorded_on is not None and recorded_on != here:
        print(f"{args.path} was recorded on {recorded_on!r}; this machine is {here!r}: rollouts are bit-identical only "
              f"on the CPU they were recorded on, so nothing was compared. To check a change here, record at its base "
              f"commit first (python -m tdhd_rl.testing.golden record {args.path}).")
        return NOT_COMPARABLE
    problems = []
    for name, task, disturbances, seed in cases:
        recorded = {k.split("/", 1)[1]: golden[k] for k in golden.files if k.startswith(f"{name}/")}
        if not recorded:
            problems.append(f"{name}: not in {args.path}")
            continue
        problems += compare(expert_trajectory(task, disturbances, seed), recorded, name)
    for line in problems:
        print(line)
    print(f"{len(cases)} case(s): " + ("bit-identical to the recording" if not problems else f"{len(problems)} difference(s)"))
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
