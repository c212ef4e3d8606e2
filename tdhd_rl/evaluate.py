"""Evaluate a checkpoint with a horizon strategy: ``python -m tdhd_rl.evaluate``.

Rollouts run through ``torchrl.collectors.Collector`` over a batch of suite envs with the
execution stack in the env (:func:`~tdhd_rl.transforms.batched_execution_env`: an executor inside
each env, the unnormalizer and the strategy over the batch). The config is checked against :class:`~tdhd_rl.config_schema.EvaluateConfig`. Every finished episode's stage successes
(hierarchical), steps and chunks are recorded; the paper's rates with Wilson 95% intervals, the
mean executed length per stage, and the per-chunk record are written to ``out_dir``.

``device=cuda`` runs the policy on the GPU; the envs (PyBullet) and the execution stack stay on
the CPU (:data:`ENV_DEVICE`). The collector moves each observation to the policy's device and
the policy's output back (its ``policy_device`` / ``env_device``), and stores the batches on the
CPU.
"""
from __future__ import annotations

import copy
import csv
import functools
import hashlib
import json
import logging
import time
from pathlib import Path

import hydra
import numpy as np
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs import TransformedEnv
from tqdm import tqdm

from tdhd_rl import keys
from tdhd_rl._io import atomic_path, write_text_atomic
from tdhd_rl.config_schema import EvaluateConfig, checked
from tdhd_rl.envs import TASKS, make_env
from tdhd_rl.envs.platform import SceneConfig
from tdhd_rl.envs.tasks.spec import ACTION_LAYOUT
from tdhd_rl.metrics import hierarchical_rates, switch_jerk
from tdhd_rl.summarize import markdown_table
from tdhd_rl.modules import compiled, load_policy
from tdhd_rl.observation import check_env_serves, env_observation, observation_groups
from tdhd_rl.transforms import JawClosureHold, MultiViewVideo, RealTimeChunking, batched_execution_env, execution_stack

log = logging.getLogger(__name__)
ENV_DEVICE = torch.device("cpu")  #: where the envs, the execution stack and the collected batches are


def validate(cfg) -> dict:
    """The config checked (types and ranges: :class:`EvaluateConfig`; the env and the checkpoint
    here), as a plain dict."""
    cfg = checked(EvaluateConfig, cfg)
    if cfg["env"]["name"] not in TASKS:
        raise ValueError(f"unknown env {cfg['env']['name']!r}; choose one of {sorted(TASKS)}.")
    if not Path(cfg["checkpoint"]).exists():
        raise FileNotFoundError(f"checkpoint {cfg['checkpoint']} does not exist (train one with python -m tdhd_rl.train).")
    return cfg


def _make_env(name: str, *, seed: int, env_cfg: dict, video: dict, video_dir: Path, serves: dict | None = None):
    """One suite env; under a :class:`MultiViewVideo` recorder when it records episodes (env 0).
    ``serves``: ``check_env_serves``'s arguments, the policy it must serve."""
    env = make_env(name, seed=seed, **env_cfg)
    if serves:
        check_env_serves(env, **serves)
    if not video.get("episodes", 0):
        return env
    return TransformedEnv(env, MultiViewVideo(video_dir, episodes=video["episodes"], every=video.get("every", 2),
                                              scale=video.get("scale", 2), prefix="env0_episode"))


def _worker_env(name: str, *, seed: int, env_cfg: dict, video: dict, video_dir: Path, stack, threads: int,
                serves: dict | None = None):
    """One unbatched env under its own copy of the execution stack: a MultiSyncCollector worker's env."""
    torch.set_num_threads(threads)
    base = _make_env(name, seed=seed, env_cfg=env_cfg, video=video, video_dir=video_dir, serves=serves)
    return TransformedEnv(base, stack)


def build(cfg: dict, policy):
    """The strategy, and the env makers (one per env) with their settings.

    The env's observation mode is ``env.observation``, or the checkpoint's when it is null (the
    default); one that lacks a group the checkpoint reads fails here, naming both."""
    strategy = instantiate(cfg["strategy"])  # validates its arguments before any env exists
    env_cfg = {k: v for k, v in cfg["env"].items() if k not in ("_target_", "name", "seed", "observation")}
    observation = env_observation(policy.observation, cfg["env"].get("observation"), checkpoint=cfg["checkpoint"])
    if policy.config.reads_image:
        if tuple(env_cfg.get("image_size", policy.config.image_size)) != tuple(policy.config.image_size):
            raise ValueError(
                f"the env renders {tuple(env_cfg['image_size'])} images but the policy expects "
                f"{tuple(policy.config.image_size)}: set env.image_size."
            )
        env_cfg["image_size"] = tuple(policy.config.image_size)
    if observation != "image":
        env_cfg["observation"] = observation  # "image" is make_env's default
    video = dict(cfg.get("video") or {})
    if video.get("episodes", 0) and "image" not in observation_groups(observation):
        log.info("no videos: the env renders no camera in observation mode %r", observation)
        video["episodes"] = 0
    serves = dict(config=policy.config, checkpoint=cfg["checkpoint"], observation=observation)
    makers = [
        functools.partial(_make_env, cfg["env"]["name"], seed=cfg["seed"] + i, env_cfg=env_cfg,
                          video={**video, "episodes": video.get("episodes", 0) if i == 0 else 0},
                          video_dir=Path(cfg["out_dir"]) / "videos", serves=serves)
        for i in range(cfg["num_envs"])
    ]
    return strategy, makers


def stack_options(cfg: dict) -> dict:
    """The execution stack's latency model, real-time chunking and jaw closure hold, from the
    config; the executor keeps its per-step trace (what :class:`_Episode` reads)."""
    rtc = cfg.get("rtc") or {}
    return {"hold_steps": cfg["hold_steps"], "latency": cfg.get("latency", "hold"), "trace": True,  # per-step record: _Episode
            "rtc": RealTimeChunking(schedule=rtc.get("schedule", "exp"), max_guidance_weight=rtc.get("max_guidance_weight", 5.0))
            if rtc.get("enabled") else None,
            "jaw_hold": JawClosureHold(cfg["jaw_hold"]) if cfg.get("jaw_hold") else None}


def jaw_hold_report(collector) -> dict | None:
    """What the jaw closure hold of ``collector``'s env stack changed (:meth:`JawClosureHold.report`);
    None where it has none or it runs in worker processes (``collector=multi_sync``)."""
    transform = getattr(getattr(collector, "env", None), "transform", None)
    for t in getattr(transform, "transforms", [transform]):
        if isinstance(t, JawClosureHold):
            return t.report()
    return None


def make_collector(cfg: dict, policy, strategy, makers):
    """``Collector`` over one batched env (``SerialEnv``, or ``ParallelEnv`` with ``parallel``), or
    ``MultiSyncCollector`` with one worker process per env (``collector=multi_sync``). Either way
    a batch reshapes to ``[env, chunk]``. The policy runs on ``cfg["device"]``, the envs on
    :data:`ENV_DEVICE`; the batches are stored there."""
    devices = dict(policy_device=torch.device(cfg.get("device", "cpu")), env_device=ENV_DEVICE, storing_device=ENV_DEVICE)
    n_envs, frames = cfg["num_envs"], cfg["num_envs"] * cfg["chunks_per_batch"]
    if cfg.get("collector", "single") == "multi_sync":
        threads = max(1, int(cfg["threads"]) // n_envs)
        stack = execution_stack(policy, strategy, **stack_options(cfg))
        workers = [
            # each worker its own copy of the stack (the unnormalizer's statistics included): the
            # collector ships the policy's tensors to the workers separately
            functools.partial(_worker_env, **maker.keywords, name=maker.args[0], stack=copy.deepcopy(stack),
                              threads=threads)
            for maker in makers
        ]
        # policy_device only: with storing_device set as well (alone or with env_device), torchrl 0.15's
        # MultiSyncCollector never delivers its first batch (tests/test_evaluate.py's multi_sync
        # test hangs); its workers' envs are on the CPU by construction, and the loop below
        # brings each batch to ENV_DEVICE
        return MultiSyncCollector(workers, policy, frames_per_batch=frames, total_frames=-1, cat_results="stack",
                                  num_sub_threads=threads, auto_register_policy_transforms=False,
                                  policy_device=devices["policy_device"])
    # the executor inside each env: the batched env's machinery runs once per chunk, not per control step
    env = batched_execution_env(makers, policy, strategy, parallel=cfg["parallel"], **stack_options(cfg))
    return Collector(env, policy, frames_per_batch=frames, total_frames=-1, auto_register_policy_transforms=False, **devices)


#: the action dims of each arm's TCP position target (ACTION_LAYOUT's "<arm>_pos"), [arms, 3]
POSITION_DIMS = np.array([[start + i for i in range(3)] for start, (name, _) in zip(
    np.cumsum([0] + [n for _, n in ACTION_LAYOUT[:-1]]), ACTION_LAYOUT) if name.endswith("_pos")])
CONTROL_HZ = SceneConfig.control_hz  #: the suite envs' control rate (jerk in m/s^3, durations in s)


class _Episode:
    """One running episode of one env: its stage successes, chunks, and from the executor's
    per-step trace the commanded positions, the chunk switches, the step at which each stage
    first succeeded and the steps the safety layer clamped."""

    def __init__(self, stages):
        self.stages = stages
        self.success = np.zeros(len(stages), bool)
        self.steps = 0
        self.chunks: list[dict] = []
        self.positions: list[np.ndarray] = []
        self.switches: list[tuple[int, int]] = []
        self.first_success = {s: None for s in stages}
        self.clamps: dict[str, int] = {}

    def add(self, step, strategy, env: int) -> None:
        nxt = step["next"]
        self.success |= np.array([bool(nxt[keys.SUCCESS, s]) for s in self.stages])
        n = int(nxt[keys.EXEC_STEPS])
        lead = int(nxt.get(keys.EXEC_HELD, torch.zeros(())) + nxt.get(keys.EXEC_CARRIED, torch.zeros(())))
        if self.chunks and n:  # from the previous chunk's last action to this one's first own action
            self.switches.append((self.steps - 1, self.steps + lead))
        trace = nxt[keys.EXEC_TRACE]
        valid = trace["valid"].numpy()
        if int(valid.sum()) != n:
            raise RuntimeError(f"the executor's trace has {int(valid.sum())} valid steps for a chunk of {n}.")
        self.positions.append(trace["action"].numpy()[valid][:, POSITION_DIMS])
        for stage in self.stages:
            hit = np.flatnonzero(trace[keys.SUCCESS, stage].numpy()[valid, 0])
            if self.first_success[stage] is None and hit.size:
                self.first_success[stage] = self.steps + int(hit[0])
        if keys.SAFETY in trace.keys():
            for flag, value in trace[keys.SAFETY].items():
                self.clamps[flag] = self.clamps.get(flag, 0) + int(value.numpy()[valid].sum())
        self.chunks.append({"env": env, "start_step": self.steps, "stage": self.stages[int(step[keys.STAGE])],
                            "exec_len": int(nxt[keys.EXEC_REQUESTED]), "steps": n,
                            "statistic": nxt[strategy.exec_statistic_key].numpy()})
        self.steps += n

    def jerk(self) -> tuple[np.ndarray, np.ndarray]:
        """:func:`~tdhd_rl.metrics.switch_jerk` of the episode's commanded TCP positions."""
        if not self.positions:
            return np.zeros(0), np.zeros(0)
        return switch_jerk(np.concatenate(self.positions), self.switches, CONTROL_HZ)

    def row(self, index: int, env: int, env_episode: int) -> dict:
        """The episode's episodes.csv row."""
        return {"episode": index, "env": env, "env_episode": env_episode,
                **{s: bool(v) for s, v in zip(self.stages, self.success)},
                "steps": self.steps, "chunks": len(self.chunks),
                # the control step at which each stage's predicate first held (its contact event:
                # the grasp, the lift, the handover, the cut), empty where it never did
                **{f"{s}_step": ("" if v is None else v) for s, v in self.first_success.items()},
                "clamped_steps": sum(self.clamps.values())}


def run_cell(cfg: dict) -> dict:
    """What a run's results depend on: the checkpoint (path and content), the env with its
    disturbances, the strategy, the trials and their seeds, the latency model. Two runs of the
    same cell give the same episodes (same machine and library versions)."""
    digest = hashlib.sha256(Path(cfg["checkpoint"]).read_bytes()).hexdigest()
    cell = {"checkpoint": str(cfg["checkpoint"]), "checkpoint_sha256": digest, "env": cfg["env"],
            "strategy": cfg["strategy"], **{k: cfg.get(k) for k in ("episodes", "num_envs", "seed", "split",
                                                                   "hold_steps", "latency", "rtc")}}
    if cfg.get("jaw_hold"):  # only where set: the cells run before the option keep resuming
        cell["jaw_hold"] = cfg["jaw_hold"]
    return json.loads(json.dumps(cell))  # as metrics.json stores it


def finished(out_dir, cell: dict) -> dict | None:
    """The metrics of a finished run of ``cell`` in ``out_dir``, or None where there is none.

    Raises:
        ValueError: ``out_dir`` holds a finished run of another cell (it is not overwritten)."""
    path = Path(out_dir) / "metrics.json"
    if not path.exists():
        return None
    metrics = json.loads(path.read_text())
    if metrics.get("cell") == cell:
        return metrics
    old = metrics.get("cell") or {}
    differ = sorted(k for k in {*cell, *old} if cell.get(k) != old.get(k))
    raise ValueError(f"{path} is a finished run of another cell (it differs in {differ}): evaluate into another "
                     f"out_dir, or set resume=false to overwrite it.")


def evaluate(cfg, policy=None) -> dict:
    """Run ``cfg`` (an evaluate config); ``policy`` (optional): the module to evaluate instead of
    ``cfg.checkpoint``'s (anything the execution stack takes, e.g. scripts/stage_routed_eval.py's
    router), whose ``config`` then stands for the checkpoint's.

    With ``resume`` (the default) a finished run of the same cell (:func:`run_cell`) in
    ``out_dir`` is returned as it is: a killed sweep re-run skips the cells it had finished."""
    cfg = validate(cfg)
    cell = run_cell(cfg)
    if cfg.get("resume", True) and policy is None:
        done = finished(cfg["out_dir"], cell)
        if done is not None:
            log.info("%s: this cell has finished, kept (resume=false re-runs it)", Path(cfg["out_dir"]) / "metrics.json")
            return done
    started = time.perf_counter()
    torch.set_num_threads(int(cfg["threads"]))
    policy = (load_policy(cfg["checkpoint"]) if policy is None else policy).eval().to(cfg["device"])
    if cfg.get("compile"):
        compiled(policy, key="compile")
    cfg = {**cfg, "policy_method": policy.config.method,
           "observation": env_observation(policy.observation, cfg["env"].get("observation"), checkpoint=cfg["checkpoint"])}
    strategy, makers = build(cfg, policy)  # the execution stack sets the policy's K for the strategy
    stages = TASKS[cfg["env"]["name"]].stages  # in the suite's order
    n_envs = cfg["num_envs"]
    collector = make_collector(cfg, policy, strategy, makers)
    episodes, chunks = [], []

    running = [_Episode(stages) for _ in range(n_envs)]
    jerk = {"at_switch": [], "elsewhere": []}
    clamps = []
    # each env contributes its first episodes up to a fixed quota: taking the first N episodes to
    # end, whichever env they come from, would over-represent short episodes
    quota = [cfg["episodes"] // n_envs + (1 if e < cfg["episodes"] % n_envs else 0) for e in range(n_envs)]
    done_per_env = [0] * n_envs
    bar = tqdm(total=cfg["episodes"], desc=f"evaluating {strategy!r}", unit="episode")
    with torch.no_grad():
        for batch in collector:
            batch = batch.to(ENV_DEVICE).reshape(n_envs, -1)  # [env, chunk] in time order per env
            for t in range(batch.shape[1]):
                for e in range(n_envs):
                    step, run = batch[e, t], running[e]
                    run.add(step, strategy, e)
                    if bool(step["next", keys.DONE]):
                        if done_per_env[e] < quota[e]:
                            done_per_env[e] += 1
                            index = len(episodes)
                            chunks.extend({"episode": index, **c} for c in run.chunks)
                            episodes.append(run.row(index, e, done_per_env[e] - 1))
                            at_switch, elsewhere = run.jerk()
                            jerk["at_switch"].append(at_switch)
                            jerk["elsewhere"].append(elsewhere)
                            clamps.append(run.clamps)
                            bar.update()
                        running[e] = _Episode(stages)
            if len(episodes) >= cfg["episodes"]:
                break
    bar.close()
    held = jaw_hold_report(collector)
    shutdown(collector)
    costs = {"wall_s": round(time.perf_counter() - started, 1),  # the cell's wall time as it ran (tdhd_rl.protocol)
             "jaw_hold_report": held,
             "jerk": {k: (float(np.mean(np.concatenate(v))) if v and np.concatenate(v).size else None)
                      for k, v in jerk.items()},
             "clamped_steps_per_episode": {f: float(np.mean([c.get(f, 0) for c in clamps]))
                                           for f in dict.fromkeys(f for c in clamps for f in c)}}
    return report({**cfg, "cell": cell}, strategy, stages, episodes, chunks, costs)


def shutdown(collector) -> None:
    """``collector.shutdown()``, then its weight sync schemes'. torchrl 0.15's
    ``MultiSyncCollector`` leaves those to their ``__del__``, which at interpreter exit blocks
    starting a queue's feeder thread: the app had written everything and never exited
    (``tests/test_evaluate.py::test_multi_sync_app_exits``)."""
    collector.shutdown()
    for scheme in (getattr(collector, "_weight_sync_schemes", None) or {}).values():
        scheme.shutdown()


def plot(out: Path, stages, chunks: list[dict], strategy) -> None:
    """exec_len histograms per stage and the mean curve of the strategy's per-step statistic per
    stage (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for stage in stages:
        lens = [c["exec_len"] for c in chunks if c["stage"] == stage]
        if lens:
            axes[0].hist(lens, bins=range(1, max(lens) + 2), alpha=0.6, label=f"{stage} (mean {np.mean(lens):.1f})")
        stat = np.array([c["statistic"] for c in chunks if c["stage"] == stage])
        if len(stat) and np.isfinite(stat).any():
            axes[1].plot(np.nanmean(stat, axis=0), label=stage)
    axes[0].set(title="executed length per chunk", xlabel="exec_len (steps)", ylabel="chunks")
    axes[1].set(title=f"mean {strategy.statistic_label}", xlabel="chunk step i", ylabel=strategy.statistic_name,
                yscale="log")
    for ax in axes:
        if ax.get_legend_handles_labels()[0]:
            ax.legend()
    fig.tight_layout()
    with atomic_path(out / "exec_len_divergence.png") as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)


def chunk_row(chunk: dict, statistic: str) -> dict:
    """A chunks.csv row: the chunk's record with its statistic summarized as why the length
    was chosen: the statistic's name, its value at the first step not executed (``exec_len``;
    empty when the whole chunk ran) and its largest value over the executed steps."""
    row = {k: v for k, v in chunk.items() if k != "statistic"}
    values, n = np.asarray(chunk["statistic"], dtype=float), chunk["exec_len"]
    executed = values[:n]
    row["statistic"] = statistic
    row["statistic_at_cut"] = float(values[n]) if n < len(values) else ""
    row["statistic_max_executed"] = float(np.nanmax(executed)) if np.isfinite(executed).any() else float("nan")
    return row


def report(cfg: dict, strategy, stages, episodes: list[dict], chunks: list[dict], costs: dict | None = None) -> dict:
    out = Path(cfg["out_dir"])
    out.mkdir(parents=True, exist_ok=True)
    name = strategy.statistic_name  # the strategy's per-step statistic: divergence, spread, ...
    if chunks:
        with atomic_path(out / f"{name}.npy") as tmp:
            np.save(tmp, np.stack([c["statistic"] for c in chunks]))  # [chunks, H], the rows of chunks.csv
        plot(out, stages, chunks, strategy)
        chunks = [chunk_row(c, name) for c in chunks]
    success = np.array([[ep[s] for s in stages] for ep in episodes], dtype=bool)
    rates = hierarchical_rates(success, stages)
    exec_by_stage = {s: [c["exec_len"] for c in chunks if c["stage"] == s] for s in stages}
    longest = strategy.max_exec_len
    metrics = {
        "strategy": repr(strategy),
        "strategy_name": cfg.get("strategy_name"),  # the conf/strategy choice, when run by Hydra
        "strategy_config": cfg["strategy"],  # what summarize reads (kind, s, s_max)
        "statistic": name,  # the per-step statistic in <statistic>.npy and chunks.csv
        "env": cfg["env"]["name"],
        "policy": cfg.get("policy_method"),  # Table I's row name (PolicyConfig.method)
        "observation": cfg.get("observation"),  # the env's observation mode
        "checkpoint": str(cfg["checkpoint"]),
        "seed": cfg.get("seed"),
        "split": cfg.get("split", "evaluation"),  # evaluation: reported trials; calibration: for choosing s_best
        "disturbances": (cfg["env"].get("disturbances") or {}),
        "disturbances_name": cfg.get("disturbances_name"),  # conf/disturbances choice and overrides
        "cell": cfg.get("cell"),  # what resume compares (run_cell)
        # the latency model (what the arm does during the hold_steps of inference) and real-time chunking
        "hold_steps": cfg.get("hold_steps"),
        "latency": cfg.get("latency", "hold"),
        "rtc": dict(cfg.get("rtc") or {"enabled": False}),
        "jaw_hold": int(cfg.get("jaw_hold") or 0),  # steps a closing jaw command was held (0: off)
        "episodes": len(episodes),
        "rates": {k: {"value": r.value, "successes": r.successes, "trials": r.trials, "ci95": r.interval} for k, r in rates.items()},
        "mean_exec_len": {s: (float(np.mean(v)) if v else None) for s, v in exec_by_stage.items()},
        # chunks cut below the strategy's longest horizon, per stage (where a gate truncated;
        # chunks.csv has each chunk's stage, episode step, length and statistic)
        "truncated_fraction": {s: (float(np.mean([n < longest for n in v])) if v and longest else None)
                               for s, v in exec_by_stage.items()},
        "mean_steps": float(np.mean([ep["steps"] for ep in episodes])) if episodes else None,
        "mean_duration_s": float(np.mean([ep["steps"] for ep in episodes])) / CONTROL_HZ if episodes else None,
        "replans_per_episode": float(np.mean([ep["chunks"] for ep in episodes])) if episodes else None,
        # the commanded TCP positions' jerk [m/s^3] in the four-step windows that overlap a
        # chunk switch (holds and carried steps included) and in the others (metrics.switch_jerk);
        # the steps the safety layer clamped per episode, per flag; what the jaw closure hold changed
        # (jaw_hold_report: its counts; None where it is off or ran in worker processes)
        **(costs or {}),
        # the recorded episodes of env 0 (MultiViewVideo), with their outcome
        "videos": {f"videos/env0_episode{ep['env_episode']}.gif": {s: ep[s] for s in stages}
                   for ep in episodes if ep["env"] == 0 and (out / "videos" / f"env0_episode{ep['env_episode']}.gif").exists()},
    }
    write_text_atomic(out / "metrics.json", json.dumps(metrics, indent=2))
    for name, rows in (("episodes.csv", episodes), ("chunks.csv", chunks)):
        if rows:
            with atomic_path(out / name) as tmp, tmp.open("w", newline="") as f:
                writer = csv.DictWriter(f, fieldnames=list(rows[0]))
                writer.writeheader()
                writer.writerows(rows)
    table = markdown_table(["strategy", *rates, "mean exec len"], [[metrics["strategy"], *map(str, rates.values()), ", ".join(
        f"{s} {v:.1f}" for s, v in metrics["mean_exec_len"].items() if v is not None)]])
    write_text_atomic(out / "results.md", "\n".join(table) + "\n")
    log.info("%s", table[-1])
    return metrics


def disturbances_name(choice: str | None, overrides) -> str:
    """A run's disturbances by name: the conf/disturbances choice (``eval``), with the
    ``env.disturbances.*`` overrides on top (``eval + env.disturbances.needle_slip=0.04``);
    ``none`` where there are neither (the env's own, all off)."""
    extra = [o.lstrip("+") for o in overrides if o.lstrip("+~").startswith("env.disturbances.")]
    return " + ".join(([choice] if choice else []) + extra) or "none"


@hydra.main(version_base="1.3", config_path="../conf", config_name="evaluate")
def main(cfg: DictConfig) -> None:
    from hydra.core.hydra_config import HydraConfig

    hydra_cfg = HydraConfig.get()
    cfg.strategy_name = hydra_cfg.runtime.choices.get("strategy")
    cfg.disturbances_name = disturbances_name(hydra_cfg.runtime.choices.get("disturbances"), hydra_cfg.overrides.task)
    metrics = evaluate(cfg)
    for k, r in metrics["rates"].items():
        lo, hi = r["ci95"]
        print(f"{k:>28}: {100 * r['value']:5.1f}%  [{100 * lo:.1f}, {100 * hi:.1f}]  ({r['successes']}/{r['trials']})")
    print("mean executed length per stage:", metrics["mean_exec_len"])


if __name__ == "__main__":
    main()
