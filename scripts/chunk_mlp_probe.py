"""A plain MLP chunk policy on the same demonstrations: is a stage's failure the policy or the data?

    python scripts/chunk_mlp_probe.py --data-dir data/needle_suite --tasks needle --prediction sample \\
        --steps 12000 --episodes 100 --out runs/mlp_probe_sample

An MLP (3 layers of 512) reads the proprioception, the tracked object state, each arm's vector
to its object-frame point (the suite's ``object_frame``) and the stage (one-hot of the
instruction), and predicts an H-step chunk in the object frame (z-scored; steps past an
episode's end hold its last action), trained with one of three heads (``--prediction``):

- ``regression``: the chunk itself, mean squared error (no noise, one chunk per observation);
- ``velocity``: flow matching as the shipped policies train it (``x_tau = tau z + (1 - tau) A``,
  the head predicts ``z - A``; ``tau ~ Beta(1.5, 1)``; 10 Euler steps);
- ``sample``: flow matching with the head predicting ``A`` (``PolicyConfig.prediction =
  "sample"``, docs/policy.md): the velocity ``(x_tau - A_hat) / tau``, the same Euler loop.

It prints the held-out first-step error of the left TCP target per stage during training, then
runs ``--episodes`` evaluation episodes of the suite through ``tdhd_rl.evaluate``'s own loop
and tables (fixed horizon ``--s``, seeds 1000+, one step of latency). A diagnostic, not a
shipped policy: docs/results.md uses it to separate the flow-matching head from the
architecture.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch
from tensordict.nn import TensorDictModuleBase
from tqdm import tqdm

from tdhd_rl import keys
from tdhd_rl._io import write_text_atomic
from tdhd_rl.data.dataset import episode_files
from tdhd_rl.data.hdf5 import read_episode
from tdhd_rl.envs.tasks import SUITES, TASKS
from tdhd_rl.envs.tasks.spec import ACTION_LAYOUT
from tdhd_rl.envs.tracking import layout_slices
from tdhd_rl.modules.prefix_encoder import instruction_texts

PREDICTIONS = ("regression", "velocity", "sample")
NUM_STEPS = 10  #: Euler steps of the flow heads (the shipped policies' default)


class Frame:
    """The suite's object frame and stages: what the features and the chunk frame are built from."""

    def __init__(self, suite):
        self.stages = list(suite.instructions.values())
        positions = [d for name, _ in suite.object_frame for d in range(layout_slices(ACTION_LAYOUT)[name].start,
                                                                          layout_slices(ACTION_LAYOUT)[name].stop)]
        self.action_dims = positions
        self.tracked_dims = list(suite.object_frame_dims(positions))
        self.rel_state, self.rel_tracked = (list(d) for d in suite.relative_dims())

    def features(self, state, tracked, instructions):
        unknown = sorted({s for s in instructions if s not in self.stages})
        if unknown:
            raise ValueError(f"instructions {unknown} are not stages of the suite ({self.stages}).")
        stage = torch.tensor([self.stages.index(s) for s in instructions])
        onehot = torch.nn.functional.one_hot(stage, len(self.stages)).float()
        relative = tracked[:, self.rel_tracked] - state[:, self.rel_state]
        return torch.cat([state, tracked, relative, onehot], -1)

    def to_frame(self, chunk, tracked, sign=-1.0):
        out = chunk.clone()
        out[:, :, self.action_dims] += sign * tracked[:, None, self.tracked_dims]
        return out


def load(frame: Frame, data_dir, tasks, split, horizon):
    xs, ys, stages = [], [], []
    files = episode_files(data_dir, tasks, split)
    if not files:
        raise FileNotFoundError(f"no {split} episodes of {tasks} under {data_dir}")
    for path in files:
        e = read_episode(path, images=False)
        actions, n = e[keys.ACTION], e[keys.ACTION].shape[0]
        index = (torch.arange(n)[:, None] + torch.arange(horizon)[None]).clamp(max=n - 1)  # hold the last action
        instructions = list(e[keys.INSTRUCTION])
        xs.append(frame.features(e[keys.STATE], e[keys.TRACKED], instructions))
        ys.append(frame.to_frame(actions[index], e[keys.TRACKED]))
        stages += instructions
    return torch.cat(xs), torch.cat(ys), stages, int(e[keys.TRACKED].shape[-1])


class ChunkMLP(torch.nn.Module):
    def __init__(self, features: int, horizon: int, action_dim: int, prediction: str, width: int = 512, depth: int = 3):
        super().__init__()
        self.horizon, self.action_dim, self.prediction = horizon, action_dim, prediction
        flow = prediction != "regression"
        layers, d = [], features + (horizon * action_dim + 1 if flow else 0)
        for _ in range(depth):
            layers += [torch.nn.Linear(d, width), torch.nn.GELU()]
            d = width
        layers.append(torch.nn.Linear(d, horizon * action_dim))
        self.net = torch.nn.Sequential(*layers)

    def head(self, x, z=None, tau=None):
        inputs = x if z is None else torch.cat([x, z.flatten(1), tau.reshape(-1, 1).expand(len(x), 1)], -1)
        return self.net(inputs).view(-1, self.horizon, self.action_dim)

    def loss(self, x, y, generator):
        if self.prediction == "regression":
            return torch.nn.functional.mse_loss(self.head(x), y)
        noise = torch.randn(y.shape, generator=generator)
        tau = torch.rand(len(y), 1, generator=generator) ** (1 / 1.5) * 0.999 + 0.001  # Beta(1.5, 1)
        x_tau = tau[..., None] * noise + (1 - tau[..., None]) * y
        out = self.head(x, x_tau, tau)
        return torch.nn.functional.mse_loss(out, y if self.prediction == "sample" else noise - y)

    @torch.no_grad()
    def sample(self, x, generator=None):
        if self.prediction == "regression":
            return self.head(x)
        z = torch.randn(len(x), self.horizon, self.action_dim, generator=generator)
        for i in range(NUM_STEPS):
            tau = torch.tensor(1.0 - i / NUM_STEPS)
            out = self.head(x, z, tau)
            v = out if self.prediction == "velocity" else (z - out) / tau
            z = z - v / NUM_STEPS
        return z


class ProbePolicy(TensorDictModuleBase):
    """The MLP as the evaluation stack's policy: env-unit samples ``[*B, K, H, A]``."""

    def __init__(self, model: ChunkMLP, frame: Frame, stats: dict, config):
        super().__init__()
        self.model, self.frame, self.stats, self.config = model, frame, stats, config
        self.in_keys = [keys.STATE, keys.TRACKED, keys.INSTRUCTION]
        self.out_keys = [keys.SAMPLES]
        self.k = 1

    observation = property(lambda self: "state")
    horizon = property(lambda self: self.model.horizon)

    def set_num_samples(self, k):
        self.k = k
        return self

    def set_extra_outputs(self, extra=()):
        return self

    def set_inpainting_guidance(self, weight):
        return self

    def unnormalizer(self, **kwargs):
        return None  # the samples are in the env's units already

    def forward(self, td):
        state = td.get(keys.STATE).reshape(-1, td.get(keys.STATE).shape[-1])
        tracked = td.get(keys.TRACKED).reshape(-1, td.get(keys.TRACKED).shape[-1])
        x = (self.frame.features(state, tracked, instruction_texts(td)) - self.stats["xm"]) / self.stats["xs"]
        chunks = [self.frame.to_frame(self.model.sample(x) * self.stats["ys"] + self.stats["ym"], tracked, sign=1.0)
                  for _ in range(self.k)]
        td.set(keys.SAMPLES, torch.stack(chunks, 1).reshape(*td.batch_size, self.k, *chunks[0].shape[1:]))
        return td


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data-dir", required=True)
    ap.add_argument("--tasks", default="needle", help="comma-separated tasks of one suite (default: needle)")
    ap.add_argument("--prediction", default="sample", choices=PREDICTIONS)
    ap.add_argument("--horizon", type=int, default=25)
    ap.add_argument("--steps", type=int, default=12000)
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--episodes", type=int, default=100, help="evaluation episodes (0: none)")
    ap.add_argument("--s", type=int, default=25, help="fixed horizon: actions executed per chunk")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", required=True, help="output folder (evaluate's reports, probe.json)")
    args = ap.parse_args(argv)
    for name in ("horizon", "steps", "batch_size", "s", "threads"):
        if getattr(args, name) < 1:
            ap.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    tasks = args.tasks.split(",")
    bad = [t for t in tasks if t not in TASKS]
    if bad:
        ap.error(f"--tasks {bad}: not tasks of {list(TASKS)}")
    suites = {TASKS[t].suite for t in tasks}
    if len(suites) != 1:
        ap.error(f"--tasks {tasks} span the suites {sorted(suites)}: give the tasks of one suite")
    suite_name = suites.pop()
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    generator = torch.Generator().manual_seed(args.seed)
    frame = Frame(SUITES[suite_name])
    x, y, _, tracked_dim = load(frame, args.data_dir, tasks, "train", args.horizon)
    xt, yt, test_stages, _ = load(frame, args.data_dir, tasks, "test", args.horizon)
    stats = {"xm": x.mean(0), "xs": x.std(0).clamp(min=1e-4), "ym": y.mean(0), "ys": y.std(0).clamp(min=1e-4)}
    xn, yn, xtn = (x - stats["xm"]) / stats["xs"], (y - stats["ym"]) / stats["ys"], (xt - stats["xm"]) / stats["xs"]
    model = ChunkMLP(x.shape[1], args.horizon, y.shape[-1], args.prediction)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=1e-4)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(opt, args.steps)
    test_stage = np.array(test_stages)

    def held_out_error() -> dict:
        left = layout_slices(ACTION_LAYOUT)["left_pos"]
        pred = model.sample(xtn, torch.Generator().manual_seed(1)) * stats["ys"] + stats["ym"]
        err = ((pred[:, 0, left] - yt[:, 0, left]).norm(dim=-1) * 1000).numpy()
        return {s: float(np.median(err[test_stage == s])) for s in frame.stages if (test_stage == s).any()}

    bar = tqdm(range(args.steps), desc=f"training the {args.prediction} MLP", unit="step")
    for step in bar:
        i = torch.randint(0, len(xn), (args.batch_size,), generator=generator)
        loss = model.loss(xn[i], yn[i], generator)
        opt.zero_grad()
        loss.backward()
        opt.step()
        schedule.step()
        if (step + 1) % 2000 == 0 or step + 1 == args.steps:
            bar.set_postfix(loss=f"{loss.item():.4f}")
            errors = held_out_error()
            tqdm.write(f"step {step + 1}: loss {loss.item():.4f}; held-out k = 0 left TCP target error (median, mm): "
                       + ", ".join(f"{s.split()[0]} {e:.2f}" for s, e in errors.items()))
    summary = {"data_dir": args.data_dir, "tasks": tasks, "prediction": args.prediction, "horizon": args.horizon,
               "steps": args.steps, "k0_left_error_mm": {s: round(e, 3) for s, e in held_out_error().items()}}
    Path(args.out).mkdir(parents=True, exist_ok=True)
    if args.episodes:
        from hydra import compose, initialize_config_dir

        import tdhd_rl.evaluate as evaluate
        from tdhd_rl.modules import PolicyConfig

        conf = Path(evaluate.__file__).resolve().parents[1] / "conf"
        env = suite_name if len(tasks) > 1 or TASKS[tasks[0]].suite == tasks[0] else tasks[0]
        # the probe's weights, so that the reports name what they evaluated
        weights = Path(args.out) / "probe.pt"
        torch.save({"model": model.state_dict(), "stats": stats, "args": vars(args)}, weights)
        overrides = [f"checkpoint={weights}", "strategy=fixed", f"strategy.s={args.s}", f"env={env}", f"episodes={args.episodes}", "num_envs=2",
                     f"threads={args.threads}", "video.episodes=0", f"out_dir={args.out}"]
        with initialize_config_dir(config_dir=str(conf), version_base="1.3"):
            cfg = compose("evaluate", overrides=overrides)
        # what the evaluation reports read of a checkpoint's config (variant, observation mode)
        config = PolicyConfig(variant="pi0", observation="state", tracked_dim=tracked_dim, horizon=args.horizon,
                              num_samples=1)
        metrics = evaluate.evaluate(cfg, policy=ProbePolicy(model.eval(), frame, stats, config))
        summary["rates"] = {name: r["value"] for name, r in metrics["rates"].items()}
        print(f"{env}: chunk MLP ({args.prediction}), fixed s = {args.s}")
        for name, r in metrics["rates"].items():
            lo, hi = r["ci95"]
            print(f"{name:>28}: {100 * r['value']:5.1f}%  [{100 * lo:.1f}, {100 * hi:.1f}]  ({r['successes']}/{r['trials']})")
    write_text_atomic(Path(args.out) / "probe.json", json.dumps(summary, indent=1))
    return summary


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
