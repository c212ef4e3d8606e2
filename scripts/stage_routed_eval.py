"""Evaluate a suite with one stage's chunks from another checkpoint: does a stage fail because of
its own policy or because of the states the stages before it leave?

    python scripts/stage_routed_eval.py --checkpoint checkpoints/needle_state.pt \\
        --route pick=runs/pick_only/policy.pt --env needle --episodes 100 --out runs/routed_pick

Each env's observation goes to the checkpoint its current stage is routed to (``--route
STAGE=CKPT``, any number; the other stages to ``--checkpoint``); every policy's samples are
mapped to the env's units with its own statistics and action frame, so the stack below them
(fixed horizon ``--s``, ``hold_steps`` 1, ``tdhd_rl.evaluate``'s collector and tables) sees
chunks in the env's units. A diagnostic, not a policy: the strategies that measure normalized
samples (TDHD's thresholds) would read them in the env's units here, so only the fixed horizon
is offered. docs/results.md compares the pick-only policy from its expert start and after the
three-stage policy's reach this way.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
from tensordict.nn import TensorDictModuleBase

from tdhd_rl import keys
from tdhd_rl.modules.prefix_encoder import instruction_texts


class StageRoutedPolicy(TensorDictModuleBase):
    """Route each env to the policy of its instruction; write env-unit samples ``[B, K, H, A]``."""

    def __init__(self, routes: dict, default):
        super().__init__()
        self.routes, self.default = dict(routes), default
        unique = {id(p): p for p in [default, *self.routes.values()]}
        self.policies = torch.nn.ModuleList(unique.values())
        self._unnormalizers = {id(p): p.unnormalizer() for p in self.policies}
        for p in self.policies:
            if p.observation != default.observation or p.horizon != default.horizon:
                raise ValueError(f"every routed policy must read {default.observation!r} and predict "
                                 f"{default.horizon} steps; one reads {p.observation!r}, {p.horizon} steps.")
        self.in_keys = sorted({k for p in self.policies for k in p.in_keys}, key=str)
        self.out_keys = [keys.SAMPLES]
        self.config = default.config

    observation = property(lambda self: self.default.observation)
    horizon = property(lambda self: self.default.horizon)

    def set_num_samples(self, k: int):
        for p in self.policies:
            p.set_num_samples(k)
        return self

    def set_extra_outputs(self, extra=()):
        for p in self.policies:
            p.set_extra_outputs(extra)
        return self

    def set_inpainting_guidance(self, weight):
        for p in self.policies:
            p.set_inpainting_guidance(weight)
        return self

    def unnormalizer(self, **kwargs):
        return None  # the samples are in the env's units already

    def forward(self, td):
        instructions = instruction_texts(td)  # one per env, flattened
        out = None
        for policy in self.policies:
            rows = [i for i, s in enumerate(instructions) if self.routes.get(s, self.default) is policy]
            if not rows:
                continue
            index = torch.tensor(rows)
            result = policy(td[index].clone())
            samples = result.get(keys.SAMPLES)  # [n, K, H, A], in this policy's normalized space
            unnormalize = self._unnormalizers[id(policy)]
            env_units = torch.stack([unnormalize.to_env_space(samples[:, k], result) for k in range(samples.shape[1])], 1)
            if out is None:
                out = env_units.new_zeros(td.shape[0], *env_units.shape[1:])
            out[index] = env_units
        td.set(keys.SAMPLES, out)
        return td


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", required=True, help="the policy of every stage not routed elsewhere")
    ap.add_argument("--route", action="append", default=[], metavar="STAGE=CKPT", help="a stage and its checkpoint")
    ap.add_argument("--env", default="needle", help="a suite or task env (conf/env)")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--s", type=int, default=25, help="fixed horizon: actions executed per chunk")
    ap.add_argument("--num-envs", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", required=True, help="output folder (evaluate's episodes.csv, metrics.json, ...)")
    args = ap.parse_args(argv)

    from hydra import compose, initialize_config_dir

    import tdhd_rl.evaluate as evaluate
    from tdhd_rl.envs.tasks import SUITES, TASKS
    from tdhd_rl.modules import load_policy

    if args.env not in TASKS:
        raise SystemExit(f"--env {args.env!r}: not a task of {list(TASKS)}.")
    suite = SUITES[TASKS[args.env].suite]
    routes = {}
    for item in args.route:
        stage, sep, path = item.partition("=")
        if not sep or stage not in suite.instructions:
            raise SystemExit(f"--route {item!r}: expected STAGE=CKPT with STAGE one of {list(suite.instructions)}.")
        routes[suite.instructions[stage]] = load_policy(path)
    router = StageRoutedPolicy(routes, load_policy(args.checkpoint))
    conf = Path(evaluate.__file__).resolve().parents[1] / "conf"
    overrides = [f"checkpoint={args.checkpoint}", "strategy=fixed", f"strategy.s={args.s}", f"env={args.env}",
                 f"episodes={args.episodes}", f"num_envs={args.num_envs}", f"threads={args.threads}",
                 "video.episodes=0", f"out_dir={args.out}"]
    with initialize_config_dir(config_dir=str(conf), version_base="1.3"):
        cfg = compose("evaluate", overrides=overrides)
    metrics = evaluate.evaluate(cfg, policy=router)  # the app's own loop and reports, this policy
    print(f"{args.env}: {args.checkpoint}, routed {', '.join(args.route) or 'nothing'}; fixed s = {args.s}")
    for name, r in metrics["rates"].items():
        lo, hi = r["ci95"]
        print(f"{name:>28}: {100 * r['value']:5.1f}%  [{100 * lo:.1f}, {100 * hi:.1f}]  ({r['successes']}/{r['trials']})")
    return metrics


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
