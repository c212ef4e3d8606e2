"""Latency per chunk of the flow-matching policy on this CPU (or a GPU), all in one run.

    python benchmarks/policy_latency.py [--variant pi05] [--repeats 50] [--threads 2] [--device cuda]
    python benchmarks/policy_latency.py --policy pi0_state [--tracked-dim 9]   # a conf/policy/*.yaml
    python benchmarks/policy_latency.py --families flow rdt octo              # the families side by side
    python benchmarks/policy_latency.py --compile                             # the denoiser head through torch.compile

``--families`` times each policy family (``PolicyConfig.family``: flow matching, the RDT-style and
the Octo-style diffusion baselines, DDIM with as many steps as the flow's Euler loop) on the same
base config, K = 1 and K = 2, all interleaved: every repeat times one call of each (family, K),
the order rotated by one each repeat; per family the median ms of each K and the median of the
per-repeat ratios K2 / K1.

(a) one sample (K = 1) and (b) the TDHD pair (K = 2, one batch, shared prefix cache) are timed
interleaved: each repeat times one call of each, in alternating order, so that the machine's
load hits both alike; b/a is the median of the per-repeat ratios. Then (c) the naive pair (two
full K = 1 passes, prefix recomputed) and the prefix encoder's and the Euler loop's shares of
(a). Prints b/a and b next to the targets (b/a <= 1.15; b <= 25 ms, one 30 Hz control period)
and b/c next to its target (<= 0.65). ``--compile`` times all of it with the denoiser's per-step
head through ``torch.compile`` (``policy.set_compiled(True)``; the warm-up calls compile) and
then each K compiled against an eager copy of the same weights, interleaved. Observations come
from a real env reset at the policy's image size, reduced to the entries the policy reads; a policy with "state" in its observation
mode gets a random tracked state of ``--tracked-dim`` dims beside them (the env's own tracker
output where the env publishes one). ``--device cuda`` runs the policy on the GPU (the observation is copied there once;
each timed call ends with ``torch.cuda.synchronize()`` so the time is the kernels', not their
launch).
"""
from __future__ import annotations

import argparse
import copy
import os
import platform
import statistics
import sys
import time

import torch

from tdhd_rl import keys
from tdhd_rl.envs import make_env
from tdhd_rl.envs.tasks import instructions
from tdhd_rl.language import InstructionTokenizer
from tdhd_rl.modules import make_policy


WARMUP = 5  #: untimed calls before each measurement


def elapsed_s(fn, sync) -> float:
    start = time.perf_counter()
    fn()
    sync()
    return time.perf_counter() - start


def median_ms(fn, repeats: int, sync=lambda: None) -> float:
    for _ in range(WARMUP):
        fn()
    sync()
    return 1e3 * statistics.median(elapsed_s(fn, sync) for _ in range(repeats))


def interleaved_ms(fn_a, fn_b, repeats: int, sync=lambda: None) -> tuple[float, float, float]:
    """Median ms of ``fn_a`` and of ``fn_b`` and the median of the per-repeat ratios b/a, each
    repeat timing one call of each (a first on even repeats, b first on odd ones)."""
    for _ in range(WARMUP):
        fn_a(), fn_b()
    sync()
    a, b = [], []
    for i in range(repeats):
        if i % 2:
            b.append(elapsed_s(fn_b, sync))
            a.append(elapsed_s(fn_a, sync))
        else:
            a.append(elapsed_s(fn_a, sync))
            b.append(elapsed_s(fn_b, sync))
    ratio = statistics.median(tb / ta for ta, tb in zip(a, b))
    return 1e3 * statistics.median(a), 1e3 * statistics.median(b), ratio


def cpu_name() -> str:
    """The CPU's model name (Linux), else what ``platform`` knows."""
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def policy_config(name: str) -> dict:
    """The fields of ``conf/policy/<name>.yaml`` (its defaults list composed)."""
    from hydra import compose, initialize_config_dir

    conf = os.path.join(os.path.dirname(os.path.abspath(__file__)), os.pardir, "conf")
    with initialize_config_dir(config_dir=os.path.abspath(conf), version_base="1.3"):
        return dict(compose(overrides=[f"+policy={name}"]).policy)


def policy_input(obs, policy):
    """An env observation reduced to what ``policy`` reads (a random tracked state where the env
    publishes none and the policy reads one)."""
    cfg = policy.config
    obs = obs.select(*policy.in_keys, strict=False)
    if cfg.reads_state and keys.TRACKED not in obs.keys(True, True):
        obs[keys.TRACKED] = torch.randn(cfg.tracked_dim, generator=torch.Generator().manual_seed(0)) * 0.02
        obs[keys.TRACKED_VALID] = torch.ones(1, dtype=torch.bool)
    return obs


def compare_families(args, overrides: dict, tokenizer, device, sync, argv) -> dict:
    """K = 1 and K = 2 of every family in ``args.families``, interleaved (see the module docstring)."""
    calls, policies = {}, {}
    for family in args.families:
        for k in (1, 2):
            policy = make_policy({**overrides, "family": family, "num_samples": k}, tokenizer=tokenizer, seed=0).eval()
            policies[family, k] = policy.to(device)
    cfg = policies[args.families[0], 1].config
    env = make_env("needle_reach", image_size=cfg.image_size, seed=0)
    reset = env.reset()
    env.close()
    for key, policy in policies.items():
        obs = policy_input(reset, policy).to(device)
        calls[key] = (lambda p=policy, o=obs: p(o.clone()))
    order = list(calls)
    times = {key: [] for key in order}
    with torch.inference_mode():
        for _ in range(WARMUP):
            for fn in calls.values():
                fn()
        sync()
        for i in range(args.repeats):
            for key in order[i % len(order):] + order[: i % len(order)]:
                times[key].append(elapsed_s(calls[key], sync))
    print(f"command: {' '.join([os.path.basename(sys.argv[0]), *(argv if argv is not None else sys.argv[1:])])}")
    print(f"machine: {cpu_name()}, {os.cpu_count()} cpus, torch {torch.__version__}, {torch.get_num_threads()} threads")
    print(f"base: {cfg.variant}, observation {cfg.observation}, H={cfg.horizon}, {cfg.num_steps} integration steps "
          f"(Euler or DDIM), {args.repeats} interleaved repeats")
    print(f"{'family':8} {'denoiser params':>16} {'K=1 ms':>8} {'K=2 ms':>8} {'K2/K1':>7}")
    out = {}
    for family in args.families:
        one, two = times[family, 1], times[family, 2]
        ratio = statistics.median(b / a for a, b in zip(one, two))
        params = sum(p.numel() for p in policies[family, 1].sampler.parameters())
        out[family] = {"K1": 1e3 * statistics.median(one), "K2": 1e3 * statistics.median(two), "K2/K1": ratio}
        print(f"{family:8} {params / 1e6:14.2f} M {out[family]['K1']:8.2f} {out[family]['K2']:8.2f} {ratio:7.3f}")
    return out


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--variant", choices=["pi0", "pi05"], default=None,
                        help="pi0 or pi05 (default: the --policy config's, else pi05)")
    parser.add_argument("--policy", default=None,
                        help="a conf/policy/<name>.yaml to time (e.g. pi0_state); default: PolicyConfig's defaults")
    parser.add_argument("--tracked-dim", type=int, default=9,
                        help="D of the tracked state where the config leaves it to the dataset (needle: 9)")
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--num-steps", type=int, default=None, help="Euler steps (default: the config's)")
    parser.add_argument("--device", default="cpu", help="where the policy runs: cpu or cuda (cuda:0)")
    parser.add_argument("--compile", action="store_true",
                        help="time the policy with its denoiser head through torch.compile (policy.set_compiled), and "
                             "print compiled / eager per K, timed interleaved in the same run")
    parser.add_argument("--families", nargs="+", default=None, choices=["flow", "rdt", "octo"],
                        help="time these policy families side by side instead (same base config)")
    args = parser.parse_args(argv)
    from tdhd_rl.config_schema import check_device

    check_device(args.device, key="--device")
    device = torch.device(args.device)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    torch.set_num_threads(args.threads)
    overrides = policy_config(args.policy) if args.policy else {}
    if args.variant or not args.policy:
        overrides["variant"] = args.variant or "pi05"
    if "state" in overrides.get("observation", "image") and overrides.get("tracked_dim") is None:
        overrides["tracked_dim"] = args.tracked_dim
    if args.num_steps:
        overrides["num_steps"] = args.num_steps
    tokenizer = InstructionTokenizer(instructions())
    if args.families:
        return compare_families(args, overrides, tokenizer, device, sync, argv)
    single = make_policy({**overrides, "num_samples": 1}, tokenizer=tokenizer, seed=0).eval()
    pair = make_policy({**overrides, "num_samples": 2}, tokenizer=tokenizer, seed=0).eval()
    pair.load_state_dict(single.state_dict())
    single.to(device), pair.to(device)
    eager = (copy.deepcopy(single), copy.deepcopy(pair)) if args.compile else None
    if args.compile:
        single.set_compiled(True), pair.set_compiled(True)
    cfg = single.config
    env = make_env("needle_reach", image_size=cfg.image_size, seed=0)
    obs = env.reset()
    env.close()
    obs = policy_input(obs, single).to(device)

    with torch.inference_mode():
        a, b, ratio = interleaved_ms(lambda: single(obs.clone()), lambda: pair(obs.clone()), args.repeats, sync)
        c = median_ms(lambda: (single(obs.clone()), single(obs.clone())), args.repeats, sync)
        prefix = median_ms(lambda: single.encoder(obs.clone()), args.repeats, sync)
        cached = single.encoder(obs.clone())
        euler = median_ms(lambda: single.sampler(cached.clone()), args.repeats, sync)
        if eager:  # compiled against eager, per K, interleaved
            speedups = [interleaved_ms(lambda e=e: e(obs.clone()), lambda p=p: p(obs.clone()), args.repeats, sync)
                        for e, p in zip(eager, (single, pair))]

    n_enc = sum(p.numel() for p in single.encoder.parameters())
    n_exp = sum(p.numel() for p in single.sampler.parameters())
    print(f"command: {' '.join([os.path.basename(sys.argv[0]), *(argv if argv is not None else sys.argv[1:])])}")
    print(f"machine: {cpu_name()}, {os.cpu_count()} cpus, torch {torch.__version__}, {torch.get_num_threads()} threads")
    if device.type == "cuda":
        print(f"device: {device}, {torch.cuda.get_device_name(device)}")
    reads = f"views {cfg.image_size[0]}x{cfg.image_size[1]}" if cfg.reads_image else ""
    if cfg.reads_state:
        reads += f"{', ' if reads else ''}tracked state D={cfg.tracked_dim} ({cfg.tracked_tokens} tokens)"
    print(f"model: {cfg.variant}, observation {cfg.observation}, prefix encoder {n_enc / 1e6:.2f} M params, action expert "
          f"{n_exp / 1e6:.2f} M params ({n_enc / n_exp:.1f}x), {single.encoder.num_prefix_tokens} prefix tokens, H={cfg.horizon}, "
          f"{cfg.num_steps} Euler steps, {reads}")
    print(f"(a) one sample, K=1                 {a:7.2f} ms   (interleaved with b)")
    print(f"    prefix encoder                  {prefix:7.2f} ms ({prefix / a:.0%} of a)")
    print(f"    Euler loop (expert x {cfg.num_steps})          {euler:7.2f} ms ({euler / a:.0%} of a)")
    print(f"(b) TDHD pair, K=2, shared prefix   {b:7.2f} ms   target <= 25 ms: {'OK' if b <= 25 else 'MISSED'}")
    print(f"(c) naive pair, prefix recomputed   {c:7.2f} ms")
    print(f"b/a = {ratio:.3f} (median of {args.repeats} interleaved pairs)   target <= 1.15: {'OK' if ratio <= 1.15 else 'MISSED'}")
    print(f"b/c = {b / c:.2f}   target <= 0.65: {'OK' if b / c <= 0.65 else 'MISSED'}")
    out = {"a": a, "b": b, "b/a": ratio, "c": c, "prefix": prefix, "euler": euler}
    if eager:
        for k, (ms_eager, ms_compiled, r) in zip((1, 2), speedups):
            print(f"compiled / eager, K={k}: {r:.3f} (median of {args.repeats} interleaved pairs; {ms_compiled:.2f} vs "
                  f"{ms_eager:.2f} ms)")
            out[f"compiled/eager K={k}"] = r
    return out


if __name__ == "__main__":
    main()
