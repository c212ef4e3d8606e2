"""Per-stage action statistics (``PolicyConfig.stage_stats``): one normalization row per stage,
selected by the instruction of each sample, in training and in execution alike."""
import pytest
import torch
from tensordict import NonTensorStack

from tdhd_rl import keys
from tdhd_rl.envs.tasks import SUITES
from tdhd_rl.modules import FlowMatchingLoss, Normalizer, compute_stats, PolicyConfig, load_policy, make_policy, save_policy
from tdhd_rl.modules.normalization import instruction_groups
from tests.test_object_frame import object_config
from tests.test_observation_policy import D, observations, train_cfg
from tests.test_policy import TOKENIZER

NEEDLE = SUITES["needle"]
STAGES = tuple(NEEDLE.instructions[s] for s in NEEDLE.stages)


def grouped_stats(groups=3, dim=14):
    g = torch.arange(groups, dtype=torch.float32)[:, None].expand(groups, dim)
    return {"mean": 10.0 * g, "std": 1.0 + g, "q01": -1.0 - g, "q99": 1.0 + 3.0 * g}


@pytest.mark.parametrize("mode", ["zscore", "quantile"])
def test_each_element_is_normalized_with_its_groups_row(mode):
    stats = grouped_stats()
    norm = Normalizer(14, mode, stats, groups=3)
    x, group = torch.randn(4, 2, 5, 14), torch.tensor([0, 2, 1, 2])
    y = norm.normalize(x, group)
    for i, gi in enumerate(group.tolist()):
        row = Normalizer(14, mode, {k: v[gi] for k, v in stats.items()})
        torch.testing.assert_close(y[i], row.normalize(x[i]))
    torch.testing.assert_close(norm.unnormalize(y, group), x, rtol=1e-4, atol=1e-4)


def test_quantile_statistics_of_an_almost_constant_dim_span_its_values():
    """A stage holds a dim almost constant (the idle arm's jaws or wrist rotation, with a few
    chunk steps that cross into the next stage): its 1% / 99% quantiles (nearly) coincide, and
    the few other values must not normalize to +-1e3..1e6."""
    g = torch.Generator().manual_seed(0)
    x = torch.ones(1000, 4)
    x[:5, 0] = 0.0                                            # 0.5% differ: q01 == q99 == 1
    x[:, 1] = 0.25                                            # constant: -1 and back exactly
    x[:, 2] = 1.5612 + 1e-4 * torch.randn(1000, generator=g)  # 0.4 mrad wide ...
    x[:8, 2] += 0.4                                           # ... and 0.8% of it 0.4 rad off
    x[:, 3] = torch.randn(1000, generator=g)                  # an ordinary dim keeps its quantiles
    stats = compute_stats(x)
    norm = Normalizer(4, "quantile", stats)
    y = norm.normalize(x)
    assert y[:, :3].abs().max() <= 1.0 + 1e-5, y.abs().max(0)
    torch.testing.assert_close(stats["q01"][3], torch.quantile(x[:, 3], 0.01))
    torch.testing.assert_close(norm.unnormalize(y), x, rtol=1e-4, atol=1e-4)


def test_a_grouped_normalizer_names_what_is_missing_or_out_of_range():
    norm = Normalizer(14, "zscore", grouped_stats(), groups=3)
    with pytest.raises(ValueError, match="holds 3 sets of statistics.*pass group="):
        norm.normalize(torch.zeros(2, 14))
    with pytest.raises(IndexError, match=r"group \[3\] outside \[0, 3\)"):
        norm.normalize(torch.zeros(2, 14), torch.tensor([0, 3]))
    with pytest.raises(ValueError, match=r"must have shape \(3, 14\), got \(14,\)"):
        Normalizer(14, "zscore", {k: v[0] for k, v in grouped_stats().items()}, groups=3)
    with pytest.raises(KeyError, match=r"instruction\(s\) \['sing'\] have no action statistics"):
        instruction_groups(["sing"], STAGES)


def test_config_checks_the_stage_instructions():
    with pytest.raises(ValueError, match="stats_instructions are only read with stage_stats=True"):
        PolicyConfig(stats_instructions=STAGES)
    with pytest.raises(ValueError, match="stats_instructions must be distinct"):
        PolicyConfig(stage_stats=True, stats_instructions=(STAGES[0], STAGES[0]))
    with pytest.raises(ValueError, match="stage_stats=True needs stats_instructions"):
        make_policy(object_config(stage_stats=True), tokenizer=TOKENIZER, seed=0)


def staged_policy(tmp_path):
    cfg = object_config(stage_stats=True, stats_instructions=STAGES, normalization="zscore")
    policy = make_policy(cfg, action_stats=grouped_stats(), tokenizer=TOKENIZER, seed=0)
    return load_policy(save_policy(policy, tmp_path / "p.pt"))  # the rows survive the checkpoint


def test_execution_unnormalizes_each_chunk_with_its_instructions_row(tmp_path):
    policy = staged_policy(tmp_path)
    assert policy.action_normalizer.groups == 3
    unnormalize = policy.unnormalizer()
    obs = observations("state", batch=3)
    obs[keys.INSTRUCTION] = NonTensorStack(*STAGES)  # one env in each stage
    chunk = torch.zeros(3, 2, policy.config.horizon, 14)
    out = unnormalize.to_env_space(chunk, obs)
    rotation = [3, 4, 5, 6]  # absolute dims: the stage's mean
    for i in range(3):
        torch.testing.assert_close(out[i][..., rotation], torch.full_like(out[i][..., rotation], 10.0 * i))
    torch.testing.assert_close(unnormalize.to_policy_space(out, obs), chunk, rtol=1e-4, atol=1e-4)
    obs[keys.INSTRUCTION] = NonTensorStack("sing", *STAGES[1:])
    with pytest.raises(KeyError, match=r"UnnormalizeChunk: instruction\(s\) \['sing'\]"):
        unnormalize.to_env_space(chunk, obs)


def test_the_loss_normalizes_targets_with_the_samples_row(tmp_path):
    policy = staged_policy(tmp_path)
    batch = observations("state", batch=2)
    batch[keys.CHUNK] = torch.zeros(2, policy.config.horizon, 14)
    losses = []
    for text in STAGES[:2]:
        batch[keys.INSTRUCTION] = NonTensorStack(text, text)
        torch.manual_seed(0)
        losses.append(FlowMatchingLoss(policy, generator=torch.Generator().manual_seed(0))(batch)["loss"])
    assert not torch.allclose(losses[0], losses[1])  # the same action is 10 std off in stage 1


@pytest.fixture(scope="module")
def two_stage_collection(tmp_path_factory):
    from tdhd_rl.collect import run

    root = tmp_path_factory.mktemp("staged")
    run(dict(suite="needle", tasks=["needle_reach", "needle_pick"], episodes_per_task=2, train_fraction=0.5,
             out_dir=str(root), image_size=[16, 16], observation="state", seed=0, max_attempts=3, workers=1))
    return root


def test_train_fills_the_stages_from_the_suite_and_computes_a_row_each(two_stage_collection, tmp_path):
    from tdhd_rl.train import Trainer

    policy_cfg = {k: v for k, v in object_config(stage_stats=True).items() if k != "tracked_dim"}
    trainer = Trainer(train_cfg(two_stage_collection, tmp_path / "run", policy=policy_cfg,
                                tasks=["needle_reach", "needle_pick"], steps=2, eval_every=2, ckpt_every=2))
    config = trainer.policy.config
    assert config.stats_instructions == STAGES and trainer.policy.action_normalizer.groups == 3
    targets, ids = trainer.train_set.delta_targets(trainer.policy.action_frame, instructions=True)
    std = trainer.policy.action_normalizer.std
    for row, text in enumerate(STAGES[:2]):  # reach and pick have samples: their own statistics
        mask = ids == trainer.train_set.instructions.index(text)
        assert mask.any()
        torch.testing.assert_close(std[row], targets[mask].std(0, unbiased=False))
    torch.testing.assert_close(std[2], targets.std(0, unbiased=False))  # no regrasp samples: pooled
    # the pick targets sit much closer to the tracked point than the reach's
    assert float(std[1, 2]) < 0.5 * float(std[0, 2])
    trainer.run()
    policy = load_policy(tmp_path / "run" / "policy.pt")
    assert policy.config.stage_stats and policy.action_normalizer.groups == 3
    assert D == policy.config.tracked_dim


def test_stage_balanced_batches_draw_every_stage_alike(two_stage_collection):
    from tdhd_rl.data.dataset import EpisodeDataset, episode_files

    ds = EpisodeDataset(episode_files(two_stage_collection, ["needle_reach", "needle_pick"], "train"), 8, observation="state")
    counts = ds.stage_counts()
    assert set(counts) == set(STAGES[:2]) and counts[STAGES[0]] > 2 * counts[STAGES[1]]  # the pick is short

    def share(balance):
        batch = ds.sample(4000, generator=torch.Generator().manual_seed(0), balance=balance)
        return sum(t == STAGES[1] for t in batch[keys.INSTRUCTION].tolist()) / 4000

    assert abs(share("stage") - 0.5) < 0.03
    assert abs(share("none") - counts[STAGES[1]] / sum(counts.values())) < 0.03
    with pytest.raises(ValueError, match=r"balance must be one of \('none', 'stage'\), got 'task'"):
        ds.sample(2, balance="task")


def test_train_rejects_an_unknown_balance():
    from tdhd_rl.config_schema import TrainConfig

    with pytest.raises(ValueError, match=r"balance must be one of \('none', 'stage'\), got 'stages'"):
        TrainConfig(balance="stages")
