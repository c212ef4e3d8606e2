"""Offline BC training: the loop runs, logs, checkpoints, and resumes to the same result."""
import pytest
import torch

from tdhd_rl.collect import run as collect
from tdhd_rl.data.dataset import EpisodeDataset, episode_files
from tdhd_rl.modules import load_policy, make_loss
from tdhd_rl.train import Trainer
from tdhd_rl import keys
from tdhd_rl.testing import tiny_policy_config

TINY = tiny_policy_config(variant="pi0", image_size=[16, 16], stem_channels=[8, 16], num_steps=4)



@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("demos")
    collect(dict(suite="needle", tasks=["needle_reach", "needle_pick"], episodes_per_task=3, train_fraction=0.67,
                 out_dir=str(root), image_size=[16, 16], seed=0, max_attempts=3, workers=1))
    return root


def cfg(data_dir, out_dir, **overrides):
    base = dict(policy=TINY, data_dir=str(data_dir), tasks=["needle_reach", "needle_pick"], out_dir=str(out_dir),
                seed=0, steps=6, batch_size=8, lr=1e-3, weight_decay=1e-4, warmup_steps=2, ema_decay=0.9,
                eval_every=3, ckpt_every=3, log_every=1, stride=1, storage="memory", resume=True, threads=1,
                augment_shift=2)
    base.update(overrides)
    return base


def test_dataset_chunks_with_padding(data_dir):
    files = episode_files(data_dir, ["needle_pick"], "train")
    assert len(files) == 2
    ds = EpisodeDataset(files, horizon=8)
    batch = ds.sample(5, generator=torch.Generator().manual_seed(0))
    assert batch[keys.CHUNK].shape == (5, 8, 14) and batch[keys.ACTION_IS_PAD].shape == (5, 8)
    assert batch[keys.INSTRUCTION][0] == "grasp the needle with the left instrument and lift it"
    # the last step of an episode has H - 1 padded steps
    last = ds.buffer[:][keys.ACTION_IS_PAD].sum(-1).max().item()
    assert last == 7


def test_several_dataset_folders_are_pooled(data_dir, tmp_path):
    other = tmp_path / "more"
    collect(dict(suite="needle", tasks=["needle_pick"], episodes_per_task=1, train_fraction=1.0, out_dir=str(other),
                 image_size=[16, 16], seed=500, max_attempts=3, workers=1, perturb=dict(rate=0.1, scale=0.003)))
    files = episode_files([data_dir, other], ["needle_pick"], "train")
    assert files == episode_files(data_dir, ["needle_pick"], "train") + [other / "needle_pick" / "episode_0.hdf5"]
    with pytest.raises(ValueError, match="empty list"):
        episode_files([], ["needle_pick"], "train")
    pooled = cfg(data_dir, tmp_path / "run", tasks=["needle_pick"], steps=2)
    pooled["data_dir"] = [str(data_dir), str(other)]
    trainer = Trainer(pooled)
    assert len(trainer.train_set.buffer) > len(EpisodeDataset(episode_files(data_dir, ["needle_pick"], "train"), 8).buffer)
    result = trainer.run()
    assert result["step"] == 2


def test_training_runs_logs_and_checkpoints(data_dir, tmp_path):
    result = Trainer(cfg(data_dir, tmp_path)).run()
    assert result["step"] == 6 and "val_loss" in result
    assert (tmp_path / "checkpoint.pt").exists()
    policy = load_policy(tmp_path / "policy.pt")
    assert policy.config.horizon == 8
    assert list((tmp_path / "train" / "scalars").glob("loss*"))


def test_delta_policy_trains_on_relative_targets(data_dir, tmp_path):
    from tdhd_rl.modules import ActionFrame, compute_stats

    dims = dict(delta_action_dims=[0, 1, 2, 7, 8, 9], delta_state_dims=[12, 13, 14, 18, 19, 20])
    trainer = Trainer(cfg(data_dir, tmp_path, policy={**TINY, **dims}, steps=2, padding="hold"))
    frame = ActionFrame(dims["delta_action_dims"], dims["delta_state_dims"])
    data = trainer.train_set.buffer[:]
    targets = trainer.train_set.delta_targets(frame)
    # every valid chunk step, relative to its own sample's state
    assert targets.shape == (int((~data[keys.ACTION_IS_PAD]).sum()), 14)
    torch.testing.assert_close(targets[0, :3], data[keys.CHUNK][0, 0, :3] - data[keys.STATE][0, 12:15])
    torch.testing.assert_close(trainer.policy.action_normalizer.mean, compute_stats(targets)["mean"])
    assert trainer.run()["step"] == 2
    assert load_policy(tmp_path / "policy.pt").config.delta_state_dims == (12, 13, 14, 18, 19, 20)


def test_init_from_fine_tunes_a_trained_policy(data_dir, tmp_path):
    from tdhd_rl.envs.tasks import instructions
    from tdhd_rl.language import InstructionTokenizer
    from tdhd_rl.modules import compute_stats, make_policy, save_policy

    stats = compute_stats(torch.randn(200, 14, generator=torch.Generator().manual_seed(0)) * 2.0 + 0.5)
    start = make_policy(TINY, seed=7, action_stats=stats, tokenizer=InstructionTokenizer(instructions()))
    ckpt = save_policy(start, tmp_path / "start.pt")
    trainer = Trainer(cfg(data_dir, tmp_path / "ft", init_from=str(ckpt), steps=2))
    # its weights and statistics, not fresh ones from the data
    for (name, a), (_, b) in zip(start.state_dict().items(), trainer.policy.state_dict().items()):
        torch.testing.assert_close(a, b, msg=name)
    torch.testing.assert_close(trainer.policy.action_normalizer.mean, stats["mean"])
    trainer.run()
    tuned = load_policy(tmp_path / "ft" / "policy.pt")
    assert any(not torch.equal(a, b) for a, b in zip(tuned.parameters(), start.parameters()))  # it trained
    torch.testing.assert_close(tuned.action_normalizer.mean, stats["mean"])  # on the same statistics
    with pytest.raises(ValueError, match=r"another policy config.*'horizon': \(16, 8\)"):
        Trainer(cfg(data_dir, tmp_path / "bad", init_from=str(ckpt), policy={**TINY, "horizon": 16}))
    with pytest.raises(FileNotFoundError, match="init_from=missing.pt does not exist"):
        Trainer(cfg(data_dir, tmp_path / "bad", init_from="missing.pt"))


def test_resume_continues_the_same_run(data_dir, tmp_path):
    straight = Trainer(cfg(data_dir, tmp_path / "a"))
    straight.run()
    Trainer(cfg(data_dir, tmp_path / "b")).run(until=3)  # interrupted after its step-3 checkpoint
    resumed = Trainer(cfg(data_dir, tmp_path / "b"))
    assert resumed.step == 3
    resumed.run()
    for (name, a), (_, b) in zip(straight.policy.state_dict().items(), resumed.policy.state_dict().items()):
        torch.testing.assert_close(a, b, msg=name)


def test_validation_leaves_the_training_unchanged(data_dir, tmp_path):
    # eval_every only sets how often the test split is read: the weights trained are the same
    often = Trainer(cfg(data_dir, tmp_path / "often", eval_every=1))
    often.run()
    seldom = Trainer(cfg(data_dir, tmp_path / "seldom", eval_every=6))
    seldom.run()
    for model in ("policy", "ema"):
        for (name, a), (_, b) in zip(getattr(often, model).state_dict().items(), getattr(seldom, model).state_dict().items()):
            assert torch.equal(a, b), f"{model}.{name}"
    logged = lambda run: (tmp_path / run / "train" / "scalars" / "val_loss.csv").read_text().splitlines()
    assert len(logged("often")) == 6 and len(logged("seldom")) == 1


@pytest.mark.parametrize("overrides, match", [(dict(steps=0), "steps"), (dict(ema_decay=1.0), "ema_decay"), (dict(lr=0), "lr"),
                                              (dict(logger="wandb"), "logger must be 'csv' or 'tensorboard', got 'wandb'"),
                                              (dict(padding="zero"), r"padding must be one of \('mask', 'hold'\), got 'zero'")])
def test_invalid_config_fails_before_work(data_dir, tmp_path, overrides, match):
    with pytest.raises(ValueError, match=match):
        Trainer(cfg(data_dir, tmp_path / "x", **overrides))
    assert not (tmp_path / "x").exists()


def test_truncated_episode_is_named_with_what_to_do(data_dir, tmp_path):
    import re
    import shutil

    from tdhd_rl.data import CorruptEpisodeError

    copy = tmp_path / "demos"
    shutil.copytree(data_dir, copy)
    bad = copy / "needle_pick" / "episode_1.hdf5"
    bad.write_bytes(bad.read_bytes()[:4096])  # a copy cut short
    with pytest.raises(CorruptEpisodeError) as err:
        Trainer(cfg(copy, tmp_path / "out"))
    message = str(err.value)
    assert str(bad) in message and "truncated" in message
    assert "tdhd_rl.collect" in message and re.search(r"move it out|delete it", message)


def test_missing_data_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="needle_reach"):
        Trainer(cfg(tmp_path / "nowhere", tmp_path / "out"))


def test_lerobot_round_trip(data_dir, tmp_path):
    from torchrl.data.datasets.lerobot import LeRobotExperienceReplay

    from tdhd_rl.data.lerobot import episodes_from_lerobot, export_lerobot, to_lerobot_replay

    files = episode_files(data_dir, ["needle_pick"], "train")
    ours = EpisodeDataset(files, horizon=8)
    # our demos as a LeRobot-format torchrl replay buffer (what other pipelines train on)
    replay = to_lerobot_replay(files)
    assert replay[:]["observation", "image", "exterior"].dtype == torch.uint8
    # ...exported to torchrl's on-disk LeRobot cache and read back by torchrl itself
    folder = export_lerobot(files, tmp_path / "lerobot", repo_id="tdhd_rl/needle_pick")
    loaded = LeRobotExperienceReplay("tdhd_rl/needle_pick", root=tmp_path / "lerobot", download=False)
    assert folder.exists() and len(loaded) == len(ours)
    # ...and back into our loader: the same samples
    theirs = EpisodeDataset.from_episodes(episodes_from_lerobot(loaded), horizon=8)
    a, b = ours.buffer[:], theirs.buffer[:]
    assert torch.equal(a[keys.CHUNK], b[keys.CHUNK]) and torch.equal(a[keys.ACTION_IS_PAD], b[keys.ACTION_IS_PAD])
    assert torch.equal(a[keys.camera_key("left_wrist")], b[keys.camera_key("left_wrist")])
    assert theirs.instructions == ours.instructions


def calibrate_cfg(checkpoint, data_dir, out, **overrides):
    base = dict(checkpoint=str(checkpoint), data_dir=str(data_dir), tasks=["needle_reach", "needle_pick"], split="test",
                observations=24, batch_size=16, quantile=0.9, s_min=2, s_max=6, xi=1e-6, seed=0, threads=1, out=str(out))
    base.update(overrides)
    return base


def test_calibrate_writes_a_strategy_the_rule_uses(data_dir, tmp_path):
    import yaml
    from hydra.utils import instantiate

    from tdhd_rl.calibrate import calibrate
    from tdhd_rl.transforms import TDHDTransform

    Trainer(cfg(data_dir, tmp_path / "run")).run()
    out = tmp_path / "strategy" / "tdhd_mine.yaml"
    summary = calibrate(calibrate_cfg(tmp_path / "run" / "policy.pt", data_dir, out))
    assert summary["observations"] == 24 and 2 <= summary["mean_exec_len"] <= 6
    assert abs(sum(summary["exec_len_fraction"].values()) - 1.0) < 1e-9
    strategy = instantiate(yaml.safe_load(out.read_text()))
    assert isinstance(strategy, TDHDTransform) and strategy.s_max == 6
    assert strategy.theta_abs == pytest.approx(summary["theta_abs"]) and strategy.theta_abs > 0
    assert out.with_suffix(".png").stat().st_size > 1000
    # same seed, same thresholds
    again = calibrate(calibrate_cfg(tmp_path / "run" / "policy.pt", data_dir, tmp_path / "again.yaml",
                                    report_dir=str(tmp_path / "reports")))
    assert (tmp_path / "reports" / "again.json").exists() and (tmp_path / "reports" / "again.png").exists()
    assert again["theta_abs"] == summary["theta_abs"] and again["r_thresh"] == summary["r_thresh"]


@pytest.mark.parametrize("overrides, match", [
    ({"quantile": 0.0}, r"quantile must be in \(0, 1\], got 0.0"),
    ({"s_min": 9}, r"s_min \(9\) must not exceed s_max \(6\)"),
    ({"observations": 0}, "observations must be a positive integer, got 0"),
    ({"split": "validation"}, "no validation episodes"),
])
def test_calibrate_rejects_bad_config(data_dir, tmp_path, overrides, match):
    from tdhd_rl.calibrate import calibrate
    from tdhd_rl.envs.tasks import instructions
    from tdhd_rl.language import InstructionTokenizer
    from tdhd_rl.modules import make_policy, save_policy

    checkpoint = save_policy(make_policy(TINY, tokenizer=InstructionTokenizer(instructions()), seed=0), tmp_path / "policy.pt")
    with pytest.raises((ValueError, FileNotFoundError), match=match):
        calibrate(calibrate_cfg(checkpoint, data_dir, tmp_path / "s.yaml", **overrides))


def test_tensorboard_logger_or_a_clear_error(data_dir, tmp_path):
    import importlib.util

    config = cfg(data_dir, tmp_path, logger="tensorboard", steps=2)
    if importlib.util.find_spec("tensorboard") is None:
        with pytest.raises(ImportError, match="pip install tensorboard"):
            Trainer(config)
    else:
        Trainer(config).run()
        assert list(tmp_path.rglob("events.out.tfevents*"))


def test_random_shift_moves_each_image_within_the_pad():
    from tdhd_rl.train import random_shift

    images = torch.randint(0, 255, (16, 3, 12, 10), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    out = random_shift(images, 2, torch.Generator().manual_seed(1))
    assert out.shape == images.shape and out.dtype == torch.uint8
    padded = torch.nn.functional.pad(images.float(), (2, 2, 2, 2), mode="replicate")
    for b in range(16):  # every output is a crop of its own padded image at some offset in [0, 4]^2
        crops = [(dy, dx) for dy in range(5) for dx in range(5)
                 if torch.equal(padded[b, :, dy:dy + 12, dx:dx + 10].to(torch.uint8), out[b])]
        assert crops, b
    assert not torch.equal(out, images)  # 16 images: some shift is not (2, 2)
    assert random_shift(images, 0, torch.Generator()) is images
    with pytest.raises(ValueError, match="augment_shift must be a non-negative integer"):
        Trainer(cfg("unused", "unused", augment_shift=-1))


def test_augment_cameras_shift_only_the_views_named(data_dir, tmp_path):
    with pytest.raises(ValueError, match=r"augment_cameras: unknown camera\(s\) \['wrist'\]"):
        Trainer(cfg(data_dir, tmp_path / "bad", augment_cameras=["wrist"]))
    trainer = Trainer(cfg(data_dir, tmp_path / "run", steps=1, augment_shift=2, augment_cameras=[keys.EXTERIOR]))
    seen, forward = [], trainer.loss.forward
    trainer.loss.forward = lambda batch: (seen.append(batch.clone()), forward(batch))[1]
    trainer.run()
    # the same draw as the run's first batch, unaugmented
    plain = trainer.train_set.sample(8, generator=torch.Generator().manual_seed(0))
    for cam in (keys.LEFT_WRIST, keys.RIGHT_WRIST):
        assert torch.equal(seen[0][keys.camera_key(cam)], plain[keys.camera_key(cam)])
    assert not torch.equal(seen[0][keys.camera_key(keys.EXTERIOR)], plain[keys.camera_key(keys.EXTERIOR)])


def test_state_noise_reaches_the_encoder_only(data_dir, tmp_path):
    with pytest.raises(ValueError, match=r"augment_state_noise must be >= 0 .* got -0.1"):
        Trainer(cfg(data_dir, tmp_path / "bad", augment_state_noise=-0.1))
    trainer = Trainer(cfg(data_dir, tmp_path / "run", steps=1, augment_state_noise=0.5))
    encoder = trainer.policy.encoder
    batch = trainer.train_set.sample(32, generator=torch.Generator().manual_seed(0))
    measured = batch.get(keys.STATE).clone()
    seen = []
    hook = encoder.register_forward_pre_hook(lambda module, args: seen.append(args[0].get(keys.STATE).clone()))
    trainer.loss(batch)
    hook.remove()
    assert torch.equal(batch.get(keys.STATE), measured)  # the batch (and the targets' frame) keeps the measured state
    scaled = (seen[0] - measured) / encoder.state_normalizer.std
    assert 0.4 < float(scaled.std()) < 0.6 and abs(float(scaled.mean())) < 0.1  # 0.5 x each dim's std
    seen.clear()
    hook = encoder.register_forward_pre_hook(lambda module, args: seen.append(args[0].get(keys.STATE).clone()))
    make_loss(trainer.policy)(batch)  # the default (and the validation loss): the measured state
    hook.remove()
    assert torch.equal(seen[0], measured)
