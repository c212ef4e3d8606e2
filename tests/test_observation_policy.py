"""The policy's observation modes (image, state, image+state): what the prefix encoder reads and
tokenizes, what the checkpoint records, and how train / evaluate / calibrate / deploy / collect
pick the mode from it.

Until the env side publishes ("observation", "tracked") (make_env(..., observation="state")) and
the dataset keeps it, the tensordicts here are built by hand, the datasets are synthetic episodes
fed through EpisodeDataset (the ``state_data`` fixture stands in for the data side), and the
end-to-end evaluation adds the tracked state to an image-mode env with a test-only transform.
"""
import re
from pathlib import Path

import pytest
import torch
from tensordict import NonTensorStack, TensorDict
from tensordict.nn import TensorDictSequential

from tdhd_rl import keys
from tdhd_rl.modules import FlowMatchingLoss, PolicyConfig, compute_stats, load_policy, make_policy, save_policy
from tdhd_rl.observation import env_observation, union_mode
from tdhd_rl.testing import tiny_policy_config
from tdhd_rl.transforms import TDHDTransform
from tests.test_policy import INSTRUCTION, TOKENIZER, fit

D = 9  #: the needle suite's tracked state: midpoint and two tips
CONF = str(Path(__file__).resolve().parents[1] / "conf")


def config(mode="state", **overrides):
    return tiny_policy_config(observation=mode, **({"tracked_dim": D} if "state" in mode else {}), **overrides)


def observations(mode="state", batch=3, seed=0, dim=D):
    """Hand-built observations of ``mode``: no image entry at all without "image"."""
    g = torch.Generator().manual_seed(seed)
    td = TensorDict({keys.STATE: torch.rand(batch, 28, generator=g) * 2 - 1}, batch_size=[batch])
    if "image" in mode:
        for cam in keys.CAMERAS:
            td[keys.camera_key(cam)] = torch.randint(0, 256, (batch, 3, 16, 16), generator=g, dtype=torch.uint8)
    if "state" in mode:
        td[keys.TRACKED] = torch.rand(batch, dim, generator=g) * 0.1
        td[keys.TRACKED_VALID] = torch.ones(batch, 1, dtype=torch.bool)
    td[keys.INSTRUCTION] = NonTensorStack(*[INSTRUCTION] * batch)
    return td


def with_noise(td, horizon=8, samples=2, seed=1):
    td = td.clone()
    td[keys.NOISE_IN] = torch.randn(td.shape[0], samples, horizon, 14, generator=torch.Generator().manual_seed(seed))
    return td


# -- config --------------------------------------------------------------------------------------
def test_config_validates_the_mode_and_tracked_dim():
    assert PolicyConfig().observation == "image" and PolicyConfig().tracked_dim is None
    with pytest.raises(ValueError, match=r"PolicyConfig.observation: unknown observation mode 'depth'; choose one of \['image', 'state', 'image\+state'\]"):
        PolicyConfig(observation="depth")
    with pytest.raises(ValueError, match="observation='state' needs tracked_dim"):
        PolicyConfig(observation="state")
    with pytest.raises(ValueError, match="tracked_dim=9 is only read with 'state'"):
        PolicyConfig(tracked_dim=9)
    with pytest.raises(ValueError, match="tracked_group must be a positive integer"):
        PolicyConfig(observation="state", tracked_dim=9, tracked_group=0)
    cfg = PolicyConfig(observation="image+state", tracked_dim=10)
    assert cfg.reads_image and cfg.reads_state and cfg.tracked_tokens == 4  # 3 + 3 + 3 + 1 (zero-padded)
    assert cfg.observation_keys() == [keys.camera_key(c) for c in keys.CAMERAS] + [keys.TRACKED]
    assert PolicyConfig(observation="state", tracked_dim=9, cameras=()).observation_keys() == [keys.TRACKED]


def test_env_observation_defaults_to_the_checkpoint_and_names_both_sides():
    assert env_observation("state", None, checkpoint="x.pt") == "state"
    assert env_observation("image", None, checkpoint="x.pt") == "image"
    assert env_observation("state", "image+state", checkpoint="x.pt") == "image+state"
    with pytest.raises(ValueError, match=r"checkpoint x.pt reads observation 'state' but env.observation='image' has no 'state'"):
        env_observation("state", "image", checkpoint="x.pt")
    with pytest.raises(ValueError, match=r"reads observation 'image\+state' but env.observation='state' has no 'image'"):
        env_observation("image+state", "state", checkpoint="x.pt")
    with pytest.raises(ValueError, match="env.observation: unknown observation mode 'rgb'"):
        env_observation("image", "rgb", checkpoint="x.pt")
    assert union_mode("image", "state") == "image+state" and union_mode("state", "state") == "state"


# -- the prefix encoder --------------------------------------------------------------------------
@pytest.mark.parametrize("variant", ["pi0", "pi05"])
def test_state_policy_and_the_tdhd_pair_need_no_image(variant):
    policy = make_policy(config(variant=variant), tokenizer=TOKENIZER, seed=0)
    assert policy.observation == "state"
    assert not any(isinstance(k, tuple) and k[:2] == keys.IMAGE for k in policy.in_keys)
    obs = observations()
    out = TensorDictSequential(policy, TDHDTransform(s_min=1, s_max=8), policy.unnormalizer())(obs)
    assert out[keys.SAMPLES].shape == (3, 2, 8, 14) and out[keys.CHUNK].shape == (3, 8, 14)
    assert out[keys.EXEC_LEN].shape == (3,) and bool(((out[keys.EXEC_LEN] >= 1) & (out[keys.EXEC_LEN] <= 8)).all())
    assert bool(torch.isfinite(out[keys.SAMPLES]).all())
    policy.set_num_samples(1)
    assert policy(observations())[keys.SAMPLES].shape == (3, 1, 8, 14)
    assert policy(observations(batch=1)[0])[keys.SAMPLES].shape == (1, 8, 14)  # unbatched


@pytest.mark.parametrize("variant", ["pi0", "pi05"])
@pytest.mark.parametrize("mode", ["image", "state", "image+state"])
def test_kv_cache_prefix_length_per_mode(mode, variant):
    policy = make_policy(config(mode, variant=variant), tokenizer=TOKENIZER, seed=0)
    cfg = policy.config
    expected = (3 * cfg.tokens_per_view if "image" in mode else 0) + cfg.max_text_tokens + (3 if "state" in mode else 0) \
        + (cfg.state_dim if variant == "pi05" else 0)
    td = policy.encoder(observations(mode))
    assert policy.encoder.num_prefix_tokens == expected
    assert td[keys.KV_CACHE].shape == (3, cfg.depth, 2, cfg.heads, expected, cfg.head_dim)
    assert td[keys.PREFIX_MASK].shape == (3, expected)


def test_state_mode_builds_no_conv_stem():
    state = make_policy(config("state"), tokenizer=TOKENIZER, seed=0)
    image = make_policy(config("image"), tokenizer=TOKENIZER, seed=0)
    assert state.encoder.stem is None and state.encoder.view_embed is None
    assert not [n for n, _ in state.named_parameters() if "stem" in n or "view_embed" in n]
    count = lambda p: sum(x.numel() for x in p.parameters())  # noqa: E731
    stem = count(image.encoder.stem) + image.encoder.view_embed.numel()
    assert count(state) == count(image) - stem + count(state.encoder.tracked_embed)
    with pytest.raises(ValueError, match="pretrained_stem encodes camera views"):
        make_policy(config("state"), tokenizer=TOKENIZER, pretrained_stem=torch.nn.Identity())


def test_image_plus_state_reads_both_groups_and_state_ignores_images():
    both = make_policy(config("image+state"), tokenizer=TOKENIZER, seed=0).eval()
    obs = with_noise(observations("image+state"))
    base = both(obs.clone())[keys.SAMPLES]
    moved = obs.clone()
    moved[keys.TRACKED] = moved[keys.TRACKED] + 0.5
    assert not torch.allclose(both(moved)[keys.SAMPLES], base)
    other_view = obs.clone()
    other_view[keys.camera_key(keys.EXTERIOR)] = 255 - other_view[keys.camera_key(keys.EXTERIOR)]
    assert not torch.allclose(both(other_view)[keys.SAMPLES], base)
    # a state policy given images as well: they are not read
    state = make_policy(config("state"), tokenizer=TOKENIZER, seed=0).eval()
    assert torch.equal(state(obs.clone())[keys.SAMPLES], state(other_view.clone())[keys.SAMPLES])


def test_the_tracked_state_is_normalized_with_its_statistics():
    tracked = torch.randn(200, D) * 0.02 + 0.05
    stats = compute_stats(tracked)
    normed = make_policy(config("state", normalization="zscore"), tracked_stats=stats, tokenizer=TOKENIZER, seed=0).eval()
    plain = make_policy(config("state", normalization="zscore"), tokenizer=TOKENIZER, seed=0).eval()
    torch.testing.assert_close(normed.encoder.tracked_normalizer.mean, stats["mean"])
    obs = with_noise(observations())
    pre = obs.clone()
    pre[keys.TRACKED] = (obs[keys.TRACKED] - stats["mean"]) / (stats["std"] + 1e-6)
    torch.testing.assert_close(normed(obs.clone())[keys.SAMPLES], plain(pre)[keys.SAMPLES], rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="tracked_stats given but observation='image'"):
        make_policy(config("image"), tracked_stats=stats, tokenizer=TOKENIZER)


def test_tracked_valid_flags_stale_tokens():
    policy = make_policy(config("state"), tokenizer=TOKENIZER, seed=0).eval()
    obs = with_noise(observations())
    fresh = policy(obs.clone())[keys.SAMPLES]
    absent = obs.clone()
    del absent[keys.TRACKED_VALID]
    assert torch.equal(policy(absent)[keys.SAMPLES], fresh)  # no flag: every report is fresh
    stale = obs.clone()
    stale[keys.TRACKED_VALID][1] = False
    assert torch.equal(policy(stale.clone())[keys.SAMPLES], fresh)  # the stale embedding starts at zero
    with torch.no_grad():
        policy.encoder.tracked_embed.stale.fill_(0.5)
    out = policy(stale)[keys.SAMPLES]
    assert not torch.allclose(out[1], fresh[1])  # a learned flag moves the stale row only
    torch.testing.assert_close(out[[0, 2]], fresh[[0, 2]])


@pytest.mark.parametrize("variant", ["pi0", "pi05"])
@pytest.mark.parametrize("mode", ["state", "image+state"])
def test_gradients_reach_every_parameter(mode, variant):
    policy = make_policy(config(mode, variant=variant), tokenizer=TOKENIZER, seed=0)
    batch = observations(mode, batch=4)
    batch[keys.TRACKED_VALID][0] = False  # the stale flag gets a gradient too
    batch[keys.CHUNK] = torch.randn(4, 8, 14)
    FlowMatchingLoss(policy)(batch)["loss"].backward()
    assert [n for n, p in policy.named_parameters() if p.grad is None or not bool(p.grad.abs().sum() > 0)] == []


@pytest.mark.slow
@pytest.mark.parametrize("variant", ["pi0", "pi05"])
def test_state_policy_learns_from_the_tracked_state(variant):
    # 32 samples with one proprioception and instruction, chunks a fixed function of the tracked
    # state: only reading it lets the loss fall 10x
    torch.manual_seed(0)
    data = observations(batch=32, seed=3)
    data[keys.STATE] = torch.zeros(32, 28)
    data[keys.TRACKED] = torch.rand(32, D) * 2 - 1
    actions = torch.tanh(data[keys.TRACKED] @ (torch.randn(D, 14) * 0.5)).unsqueeze(1) * (1 + torch.linspace(0, 1, 8).view(1, 8, 1))
    data[keys.CHUNK] = actions
    policy = make_policy(config("state", variant=variant), action_stats=compute_stats(actions),
                         tracked_stats=compute_stats(data[keys.TRACKED]), tokenizer=TOKENIZER, seed=0)
    start, end = fit(policy, data, 300)
    assert end < start / 10, (start, end)


class TestBadInputs:
    def setup_method(self):
        self.policy = make_policy(config("state"), tokenizer=TOKENIZER, seed=0)

    def test_missing_tracked_state(self):
        obs = observations()
        del obs[keys.TRACKED]
        with pytest.raises(KeyError, match=r"observation='state'.*\('observation', 'tracked'\)"):
            self.policy(obs)

    def test_wrong_tracked_dim(self):
        with pytest.raises(ValueError, match=r"expected \[\*B, 9\] \(tracked_dim\), got \(3, 10\)"):
            self.policy(observations(dim=10))


# -- checkpoints ---------------------------------------------------------------------------------
@pytest.mark.parametrize("mode", ["state", "image+state"])
def test_checkpoint_round_trip_keeps_the_mode(mode, tmp_path):
    stats = compute_stats(torch.randn(100, D) * 0.03 + 0.1)
    policy = make_policy(config(mode), tracked_stats=stats, tokenizer=TOKENIZER, seed=0)
    path = save_policy(policy, tmp_path / "policy.pt")
    payload = torch.load(path, weights_only=True)
    assert payload["config"]["observation"] == mode and payload["config"]["tracked_dim"] == D
    torch.testing.assert_close(payload["tracked_stats"]["q99"], stats["q99"])
    restored = load_policy(path)
    assert restored.config == policy.config and restored.observation == mode
    torch.testing.assert_close(restored.encoder.tracked_normalizer.std, stats["std"])
    obs = with_noise(observations(mode))
    assert torch.equal(restored(obs.clone())[keys.SAMPLES], policy(obs.clone())[keys.SAMPLES])
    from tdhd_rl.modules import checkpoint_config

    assert checkpoint_config(path).observation == mode


def test_a_checkpoint_without_the_mode_loads_as_image(tmp_path):
    policy = make_policy(config("image"), tokenizer=TOKENIZER, seed=0)
    payload = torch.load(save_policy(policy, tmp_path / "new.pt"), weights_only=True)
    for field in ("observation", "tracked_dim", "tracked_group"):
        del payload["config"][field]  # as written before the observation modes existed
    del payload["tracked_stats"]
    torch.save(payload, tmp_path / "old.pt")
    old = load_policy(tmp_path / "old.pt")
    assert old.observation == "image" and old.config.tracked_dim is None and old.encoder.tracked_embed is None
    obs = with_noise(observations("image"))
    assert torch.equal(old(obs.clone())[keys.SAMPLES], policy(obs.clone())[keys.SAMPLES])


@pytest.mark.parametrize("suite", ["needle", "tissue"])
def test_shipped_checkpoints_read_images(suite):
    path = Path(__file__).resolve().parents[1] / "checkpoints" / f"pi0_{suite}.pt"
    policy = load_policy(path)
    assert policy.observation == "image" and policy.encoder.stem is not None


# -- Hydra configs -------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["pi0_state", "pi05_state"])
def test_state_policy_configs_compose_with_train(name):
    from hydra import compose, initialize_config_dir

    from tdhd_rl.config_schema import TrainConfig, checked

    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose(config_name="train", overrides=[f"policy={name}", "out_dir=/tmp/unused"])
    cfg = checked(TrainConfig, cfg)
    assert cfg["policy"]["observation"] == "state" and cfg["policy"]["tracked_dim"] is None  # from the dataset
    policy = make_policy({**cfg["policy"], "tracked_dim": D}, tokenizer=TOKENIZER, seed=0)
    assert policy.config.variant == name.split("_")[0] and policy.encoder.stem is None
    assert sum(p.numel() for p in policy.parameters()) < 600_000  # small: no stem, width 128, depth 3
    out = policy(observations(batch=2))
    assert out[keys.SAMPLES].shape == (2, 2, 50, 14)


# -- training ------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def state_collection(tmp_path_factory):
    """A real state-only collection (``tdhd_rl.collect observation=state``): 3 train and 1 test
    needle_reach episodes, nothing rendered."""
    from tdhd_rl.collect import run

    root = tmp_path_factory.mktemp("demos")
    run(dict(suite="needle", tasks=["needle_reach"], episodes_per_task=4, train_fraction=0.75, out_dir=str(root),
             image_size=[16, 16], observation="state", seed=0, max_attempts=3, workers=1))
    return root


@pytest.fixture
def state_data(state_collection, tmp_path):
    """``state_data()``: the state-only collection's folder and its train episodes' tracked
    states; ``state_data(tracked=False)``: a copy whose files lack ("observation", "tracked")
    (as recorded before the tracked state existed)."""
    import shutil

    import h5py

    from tdhd_rl.data import read_episode
    from tdhd_rl.data.dataset import episode_files

    def make(tracked=True):
        root = state_collection
        if not tracked:
            root = tmp_path / "untracked"
            shutil.copytree(state_collection, root)
            for path in root.rglob("*.hdf5"):
                with h5py.File(path, "r+") as f:
                    del f["observations/tracked"], f["observations/tracked_valid"]
        files = episode_files(root, ["needle_reach"], "train")
        return root, [read_episode(p, images=False) for p in files] if tracked else None

    return make


def train_cfg(data_dir, out_dir, **overrides):
    base = dict(policy={k: v for k, v in config("state").items() if k != "tracked_dim"}, data_dir=str(data_dir),
                tasks=["needle_reach"], out_dir=str(out_dir), seed=0, steps=3, batch_size=8, lr=1e-3, warmup_steps=1,
                ema_decay=0.9, eval_every=3, ckpt_every=3, log_every=1, threads=1, augment_shift=2)
    base.update(overrides)
    return base


def test_train_a_state_policy_on_tracked_demonstrations(state_data, tmp_path):
    from tdhd_rl.train import Trainer

    root, episodes = state_data()
    trainer = Trainer(train_cfg(root, tmp_path / "run"))
    assert len(episodes) == 3 and trainer.policy.config.tracked_dim == D  # from the dataset
    tracked = torch.cat([ep[keys.TRACKED] for ep in episodes])
    torch.testing.assert_close(trainer.policy.encoder.tracked_normalizer.mean, compute_stats(tracked)["mean"])
    result = trainer.run()
    assert result["step"] == 3 and torch.isfinite(torch.tensor(result["val_loss"]))
    policy = load_policy(tmp_path / "run" / "policy.pt")
    assert policy.observation == "state" and policy.config.tracked_dim == D
    torch.testing.assert_close(policy.encoder.tracked_normalizer.mean, compute_stats(tracked)["mean"])
    # resuming the run in the same folder with another policy config is refused
    other = {**train_cfg(root, "")["policy"], "variant": "pi0"}
    with pytest.raises(ValueError, match=r"out_dir=.*run holds a run of another policy config.*'variant': \('pi0', None\)"):
        Trainer(train_cfg(root, tmp_path / "run", policy=other))
    with pytest.raises(ValueError, match=r"policy.tracked_dim=4 but the dataset .* has \('observation', 'tracked'\) of size 9"):
        Trainer(train_cfg(root, tmp_path / "other", policy={**train_cfg(root, "")["policy"], "tracked_dim": 4}))


def test_train_names_the_dataset_and_the_entry_it_lacks(state_data, tmp_path):
    from tdhd_rl.train import Trainer

    root, _ = state_data(tracked=False)
    with pytest.raises(ValueError, match=rf"{re.escape(str(root))}/needle_reach/episode_\d.hdf5: observation='state' needs the tracked "
                                         r"object state \('observation', 'tracked'\), but the episode has none"):
        Trainer(train_cfg(root, tmp_path / "run"))
    # an image policy on a recording without views: the file and the camera entry are named
    with pytest.raises(ValueError, match=rf"{re.escape(str(root))}/needle_reach/episode_\d.hdf5: observation='image' needs the camera "
                                         r"views, but the episode has no \('observation', 'image', 'exterior'\)"):
        Trainer(train_cfg(root, tmp_path / "run", policy=tiny_policy_config(variant="pi0")))


def test_calibrate_names_the_dataset_and_the_entry_it_lacks(state_data, tmp_path):
    from tdhd_rl.calibrate import calibrate

    root, _ = state_data(tracked=False)
    checkpoint = save_policy(make_policy(config("state"), tokenizer=TOKENIZER, seed=0), tmp_path / "policy.pt")
    with pytest.raises(ValueError, match=rf"{re.escape(str(root))}/needle_reach/episode_3.hdf5: observation='state' needs the "
                                         r"tracked object state \('observation', 'tracked'\)"):
        calibrate(dict(checkpoint=str(checkpoint), data_dir=str(root), tasks=["needle_reach"], observations=4,
                       batch_size=4, s_min=1, s_max=6, threads=1, out=str(tmp_path / "s.yaml")))


def test_calibrate_a_state_checkpoint(state_data, tmp_path):
    from tdhd_rl.calibrate import calibrate

    root, _ = state_data()
    checkpoint = save_policy(make_policy(config("state"), tokenizer=TOKENIZER, seed=0), tmp_path / "policy.pt")
    summary = calibrate(dict(checkpoint=str(checkpoint), data_dir=str(root), tasks=["needle_reach"], observations=8,
                             batch_size=4, s_min=1, s_max=6, threads=1, out=str(tmp_path / "s.yaml")))
    assert summary["observations"] == 8 and 1 <= summary["mean_exec_len"] <= 6


# -- the apps build the env the checkpoint needs -------------------------------------------------
@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    root = tmp_path_factory.mktemp("ckpt")
    return {mode: save_policy(make_policy(config(mode, variant="pi0", horizon=12), tokenizer=TOKENIZER, seed=0), root / f"{mode}.pt")
            for mode in ("image", "state", "image+state")}


def eval_cfg(checkpoint, out_dir, *overrides):
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose(config_name="evaluate", overrides=[
            f"checkpoint={checkpoint}", "strategy=fixed", "strategy.s=5", "env=needle_reach", "env.image_size=[16,16]",
            "env.max_steps=10", "episodes=1", "num_envs=1", "chunks_per_batch=2", "threads=1", f"out_dir={out_dir}", *overrides])
    return OmegaConf.to_container(cfg, resolve=False)


@pytest.mark.parametrize("mode", ["image", "state", "image+state"])
def test_evaluate_defaults_the_env_to_the_checkpoints_mode(checkpoints, tmp_path, mode):
    from tdhd_rl.evaluate import build, validate

    cfg = validate(eval_cfg(checkpoints[mode], tmp_path))
    assert cfg["env"]["observation"] is None  # unset: the checkpoint's
    strategy, makers = build(cfg, load_policy(checkpoints[mode]))
    env_cfg = makers[0].keywords["env_cfg"]
    assert env_cfg.get("observation", "image") == mode  # "image" is make_env's default: not passed
    assert makers[0].keywords["video"]["episodes"] == (2 if "image" in mode else 0)  # no views, no videos
    # the env's image size must be the policy's only where the policy reads images
    other_size = validate(eval_cfg(checkpoints[mode], tmp_path, "env.image_size=[32,32]"))
    if "image" in mode:
        with pytest.raises(ValueError, match=r"renders \(32, 32\) images but the policy expects \(16, 16\)"):
            build(other_size, load_policy(checkpoints[mode]))
    else:
        build(other_size, load_policy(checkpoints[mode]))


@pytest.mark.parametrize("mode, env_mode", [("state", "image"), ("image", "state"), ("image+state", "state"), ("image+state", "image")])
def test_evaluate_refuses_an_env_observation_that_lacks_what_the_checkpoint_reads(checkpoints, tmp_path, mode, env_mode):
    from tdhd_rl.evaluate import evaluate

    with pytest.raises(ValueError, match=rf"checkpoint {re.escape(str(checkpoints[mode]))} reads observation '{re.escape(mode)}' "
                                         rf"but env.observation='{env_mode}' has no"):
        evaluate(eval_cfg(checkpoints[mode], tmp_path, f"env.observation={env_mode}"))


def test_evaluate_accepts_an_env_that_publishes_more(checkpoints, tmp_path):
    from tdhd_rl.evaluate import build, validate

    cfg = validate(eval_cfg(checkpoints["state"], tmp_path, "env.observation=image+state"))
    _, makers = build(cfg, load_policy(checkpoints["state"]))
    assert makers[0].keywords["env_cfg"]["observation"] == "image+state"


def test_evaluate_a_state_checkpoint_end_to_end(checkpoints, tmp_path):
    import tdhd_rl.evaluate

    metrics = tdhd_rl.evaluate.evaluate(eval_cfg(checkpoints["state"], tmp_path))
    assert metrics["episodes"] == 1 and metrics["observation"] == "state" and metrics["policy"] == "pi0"
    assert metrics["videos"] == {}


def test_evaluate_checks_the_env_serves_the_checkpoint(checkpoints, tmp_path, monkeypatch):
    """An env that ignores the mode it was asked for fails before the first chunk."""
    import tdhd_rl.evaluate
    from tdhd_rl.envs import make_env

    monkeypatch.setattr(tdhd_rl.evaluate, "make_env", lambda name, observation="image", **kw: make_env(name, **kw))
    cfg = tdhd_rl.evaluate.validate(eval_cfg(checkpoints["state"], tmp_path))
    _, makers = tdhd_rl.evaluate.build(cfg, load_policy(checkpoints["state"]))
    with pytest.raises(ValueError, match=r"reads \('observation', 'tracked'\) but the env it was given \(observation='state'\) has no such entry"):
        makers[0]()


class FakeHardwareEnv:
    """What deploy.build needs of the hardware factory's result, recording how it was built."""

    built: list = []

    def __init__(self, **kwargs):
        FakeHardwareEnv.built.append(kwargs)
        from torchrl.data import Composite, Unbounded

        spec = {keys.TRACKED: Unbounded(shape=(D,))} if "state" in kwargs.get("observation", "image") else {
            keys.camera_key(c): Unbounded(shape=(3, 16, 16)) for c in keys.CAMERAS}
        self.observation_spec = Composite(spec)
        self.closed = False

    def close(self):
        self.closed = True


def test_deploy_builds_the_env_the_checkpoint_reads(checkpoints, monkeypatch):
    import tdhd_rl.deploy

    monkeypatch.setattr(tdhd_rl.deploy, "TransformedEnv", lambda base, stack: base)
    env_cfg = {"_target_": f"{__name__}.FakeHardwareEnv", "name": "needle_reach", "image_size": [16, 16]}
    cfg = {"checkpoint": str(checkpoints["state"]), "strategy": {"_target_": "tdhd_rl.transforms.FixedHorizon", "s": 5}, "hold_steps": 0}
    env, policy = tdhd_rl.deploy.build({**cfg, "env": env_cfg})
    assert FakeHardwareEnv.built[-1]["observation"] == "state" and policy.observation == "state"
    tdhd_rl.deploy.build({**cfg, "checkpoint": str(checkpoints["image"]), "env": {**env_cfg, "observation": None}})
    assert "observation" not in FakeHardwareEnv.built[-1]  # image: the factory's default, not passed
    count = len(FakeHardwareEnv.built)
    with pytest.raises(ValueError, match=rf"checkpoint {re.escape(str(checkpoints['state']))} reads observation 'state' but env.observation='image'"):
        tdhd_rl.deploy.build({**cfg, "env": {**env_cfg, "observation": "image"}})
    assert len(FakeHardwareEnv.built) == count  # refused before the env was built


def test_collect_builds_the_env_the_takeover_checkpoint_reads(checkpoints, tmp_path):
    from tdhd_rl.collect import _env_observation, validate

    base = dict(suite="needle", tasks=["needle_reach"], episodes_per_task=1, out_dir=str(tmp_path), workers=1)
    cfg = validate({**base, "takeover": {"checkpoint": str(checkpoints["state"]), "max_step": 5}})
    assert cfg["takeover"]["observation"] == "state"
    # what the collection records (observation=image: the views and the tracked state) joined with
    # what the checkpoint reads
    assert _env_observation(cfg) == "image+state"
    assert _env_observation({**cfg, "observation": "state"}) == "state"
    image = validate({**base, "takeover": {"checkpoint": str(checkpoints["image"]), "max_step": 5}})
    assert _env_observation(image) == "image+state" and _env_observation(validate(base)) == "image+state"
    # a state-only collection taken over by an image policy renders the views the policy reads
    assert _env_observation({**image, "observation": "state"}) == "image+state"
