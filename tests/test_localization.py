"""Localization supervision: labels stored with the demonstrations, a training-only head on the
views' keypoints, its loss, checkpoints and the training loop."""
import h5py
import pytest
import torch

from tdhd_rl import keys
from tdhd_rl.collect import run as collect
from tdhd_rl.data import read_episode
from tdhd_rl.data.dataset import EpisodeDataset, episode_files
from tdhd_rl.envs import make_env, make_expert
from tdhd_rl.envs.tasks import instructions
from tdhd_rl.language import InstructionTokenizer
from tdhd_rl.modules import FlowMatchingLoss, PolicyConfig, load_policy, make_policy, save_policy
from tdhd_rl.modules.localization import localization_errors
from tdhd_rl.testing import tiny_policy_config
from tdhd_rl.train import Trainer

TOKENIZER = InstructionTokenizer(instructions())
TINY = tiny_policy_config(variant="pi0", image_size=[16, 16], stem_channels=[8, 16], num_steps=4)
LOCALIZE = {**TINY, "keypoints_per_view": 4, "localization_weight": 1.0}
D = 9  # the needle suite's tracked layout: midpoint, tip, swage


def test_config_names_what_the_head_needs():
    with pytest.raises(ValueError, match="keypoints_per_view >= 1"):
        PolicyConfig(**{**TINY, "localization_weight": 1.0, "localization_dim": D})
    with pytest.raises(ValueError, match="'image' in the observation mode"):
        PolicyConfig(**{**TINY, "observation": "state", "tracked_dim": D, "keypoints_per_view": 4,
                        "localization_weight": 1.0, "localization_dim": D})
    with pytest.raises(ValueError, match="needs localization_dim"):
        PolicyConfig(**LOCALIZE)
    with pytest.raises(ValueError, match="only read with localization_weight > 0"):
        PolicyConfig(**{**TINY, "localization_dim": D})
    with pytest.raises(ValueError, match="localization_weight must be a finite number >= 0, got -1"):
        PolicyConfig(**{**LOCALIZE, "localization_weight": -1, "localization_dim": D})
    assert not PolicyConfig(**TINY).localization


def test_stem_strides_set_the_keypoint_map_resolution(tmp_path):
    from tdhd_rl.modules.localization import load_stem, save_stem
    from tdhd_rl.modules.prefix_encoder import ConvStem

    images = torch.randint(0, 255, (2, 3, 16, 16), dtype=torch.uint8)
    for strides, side in (((), 4), ((2, 2), 4), ((2, 1), 8)):
        stem = ConvStem.from_config(PolicyConfig(**{**LOCALIZE, "localization_dim": D, "stem_strides": strides}))
        assert stem.body(images.float()).shape[-2:] == (side, side)  # 16 px / the strides' product
        tokens, points = stem.encode(images)
        assert tokens.shape == (2, 4 + 4, 32) and points.shape == (2, 4, 2)  # the same tokens at any resolution
    with pytest.raises(ValueError, match=r"stem_strides must give a stride of 1 or 2 for each of the 2 stem_channels \[8, 16\], got \[2\]"):
        PolicyConfig(**{**TINY, "stem_strides": (2,)})
    with pytest.raises(ValueError, match=r"got \[2, 3\]"):
        PolicyConfig(**{**TINY, "stem_strides": (2, 3)})
    # a stem file records its strides; one of other strides (or one that predates the field: all 2) is refused
    fine = policy()
    coarse = make_policy({**LOCALIZE, "localization_dim": D, "stem_strides": (2, 2)}, tokenizer=TOKENIZER, seed=0)
    save_stem(tmp_path / "stem.pt", coarse.encoder.stem, coarse.encoder.localization_head, coarse.config)
    load_stem(fine.encoder, tmp_path / "stem.pt")  # (2, 2) is the default
    fine = make_policy({**LOCALIZE, "localization_dim": D, "stem_strides": (2, 1)}, tokenizer=TOKENIZER, seed=0)
    with pytest.raises(ValueError, match=r"stem_strides.: \(\(2, 1\), \(2, 2\)\)"):
        load_stem(fine.encoder, tmp_path / "stem.pt")
    blob = torch.load(tmp_path / "stem.pt", weights_only=True)
    del blob["config"]["stem_strides"]
    torch.save(blob, tmp_path / "old.pt")
    with pytest.raises(ValueError, match="stem_strides"):
        load_stem(fine.encoder, tmp_path / "old.pt")
    load_stem(policy().encoder, tmp_path / "old.pt")


def batch(n=6, seed=0, labels=True):
    g = torch.Generator().manual_seed(seed)
    td = {
        keys.STATE: torch.randn(n, 28, generator=g),
        keys.CHUNK: torch.randn(n, 8, 14, generator=g),
        **{keys.camera_key(c): torch.randint(0, 255, (n, 3, 16, 16), generator=g, dtype=torch.uint8) for c in keys.CAMERAS},
    }
    if labels:
        td[keys.OBJECT_LABELS] = torch.randn(n, D, generator=g) * 0.02
    from tensordict import NonTensorStack, TensorDict

    out = TensorDict(td, batch_size=[n])
    out.set(keys.INSTRUCTION, NonTensorStack(*[instructions()[0]] * n))
    return out


def policy(seed=0):
    return make_policy({**LOCALIZE, "localization_dim": D}, tokenizer=TOKENIZER, seed=seed)


def test_the_loss_adds_the_localization_term_and_trains_the_keypoints():
    p = policy()
    loss = FlowMatchingLoss(p, generator=torch.Generator().manual_seed(0))
    out = loss(batch())
    weight = p.config.localization_weight
    torch.testing.assert_close(out["loss"], out["loss_flow"] + weight * out["loss_localization"])
    assert out["localization_prediction"].shape == (6, len(keys.CAMERAS), D)
    # the head's gradient reaches the stem's keypoint maps (what the prefix tokens embed)
    p.zero_grad()
    loss_fn = FlowMatchingLoss(p, generator=torch.Generator().manual_seed(0))
    loss_fn(batch())["loss"].backward()
    assert p.encoder.stem.keypoints.heat.weight.grad.abs().sum() > 0
    assert all(m.weight.grad is not None for m in p.encoder.localization_head.mlps[0] if hasattr(m, "weight"))
    # without labels the loss says what is missing and how to get it
    with pytest.raises(KeyError, match=r"no \('labels', 'objects'\).*python -m tdhd_rl.collect"):
        loss(batch(labels=False))


def test_the_head_learns_the_labels_of_a_fixed_batch():
    torch.manual_seed(0)
    p = policy()
    data = batch(n=16, seed=3)
    head = p.encoder.localization_head
    opt = torch.optim.Adam(p.parameters(), lr=3e-3)
    loss = FlowMatchingLoss(p, generator=torch.Generator().manual_seed(0))
    first = None
    for _ in range(60):
        out = loss(data)
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
        first = out["loss_localization"].item() if first is None else first
    last = loss(data)["loss_localization"].item()
    assert last < 0.2 * first
    errors = localization_errors(head, loss(data)["localization_prediction"], data[keys.OBJECT_LABELS],
                                 (("midpoint", 3), ("tip", 3), ("swage", 3)))
    assert set(errors) == {"midpoint", "tip", "swage"} and errors["midpoint"].shape == (16, len(keys.CAMERAS))


def test_inference_never_calls_the_head():
    p = policy().eval()

    def refuse(*args, **kwargs):
        raise AssertionError("the localization head ran at inference")

    p.encoder.localization_head.forward = refuse
    td = batch(n=2, labels=False).exclude(keys.CHUNK)
    out = p(td)
    assert out[keys.SAMPLES].shape == (2, p.num_samples, 8, 14)
    assert keys.KEYPOINTS not in out.keys(True)


def test_localize_gives_each_views_estimate_in_metres():
    p = policy().eval()
    obs = batch(n=3, labels=False).exclude(keys.CHUNK)
    enc = p.encoder(obs.clone(), keypoints=True)
    head = p.encoder.localization_head
    expected = head.normalizer.unnormalize(head(enc[keys.KEYPOINTS], enc[keys.NORM_STATE]))
    torch.testing.assert_close(p.encoder.localize(obs), expected)
    assert keys.KV_CACHE not in obs.keys(True)  # the observations are left as they were
    with pytest.raises(ValueError, match="needs the localization head"):
        make_policy(TINY, tokenizer=TOKENIZER, seed=0).encoder.localize(obs)


def test_checkpoint_keeps_the_head_and_its_label_statistics(tmp_path):
    stats = {"mean": torch.arange(D, dtype=torch.float32), "std": torch.ones(D) * 0.01,
             "q01": torch.zeros(D), "q99": torch.ones(D), "min": torch.zeros(D), "max": torch.ones(D)}
    p = make_policy({**LOCALIZE, "localization_dim": D}, label_stats=stats, tokenizer=TOKENIZER, seed=0)
    path = save_policy(p, tmp_path / "policy.pt")
    q = load_policy(path)
    assert q.config.localization and q.config.localization_dim == D
    torch.testing.assert_close(q.encoder.localization_head.normalizer.mean, stats["mean"])
    for a, b in zip(p.encoder.localization_head.parameters(), q.encoder.localization_head.parameters()):
        torch.testing.assert_close(a, b)
    with pytest.raises(ValueError, match="no localization head"):
        make_policy(TINY, label_stats=stats, tokenizer=TOKENIZER)


@pytest.fixture(scope="module")
def labelled(tmp_path_factory):
    root = tmp_path_factory.mktemp("labelled")
    collect(dict(suite="needle", tasks=["needle_reach"], episodes_per_task=3, train_fraction=0.67, out_dir=str(root),
                 image_size=[16, 16], seed=0, max_attempts=3, workers=1))
    return root


def test_collection_stores_the_noise_free_object_positions(labelled):
    path = episode_files(labelled, ["needle_reach"], "train")[0]
    episode = read_episode(path)
    labels = episode[keys.OBJECT_LABELS]
    assert labels.shape == (episode.shape[0], D) and labels.dtype == torch.float32
    # the same episode replayed on a privileged env: the labels are its noise-free tracked state
    seed = int(episode.get_non_tensor("meta")["seed"])
    env = make_env("needle_reach", privileged=True, seed=seed, image_size=(16, 16), observation="image+state")
    rollout = env.rollout(env.max_steps, make_expert(env))
    torch.testing.assert_close(labels, rollout[keys.PRIVILEGED, "tracked"].float()[: labels.shape[0]])
    # the tracker's report differs from them (noise, latency): the labels are not the report
    assert not torch.equal(labels, episode[keys.TRACKED])
    ds = EpisodeDataset([path], horizon=8)
    assert ds.label_dim == D and ds.object_labels().shape == (len(ds), D)


def train_cfg(data_dir, out_dir, **overrides):
    base = dict(policy=LOCALIZE, data_dir=str(data_dir), tasks=["needle_reach"], out_dir=str(out_dir), seed=0, steps=3,
                batch_size=8, lr=1e-3, warmup_steps=1, ema_decay=0.9, eval_every=3, ckpt_every=3, log_every=1, threads=1,
                augment_shift=2)
    base.update(overrides)
    return base


def test_training_with_the_head_logs_each_views_error(labelled, tmp_path):
    trainer = Trainer(train_cfg(labelled, tmp_path / "run"))
    assert trainer.policy.config.localization_dim == D  # from the dataset
    labels = trainer.train_set.object_labels()
    torch.testing.assert_close(trainer.policy.encoder.localization_head.normalizer.mean, labels.mean(0))
    result = trainer.run()
    assert {"loss_flow", "loss_localization"} <= set(result)
    for cam in keys.CAMERAS:
        assert result[f"val_localization_mm/{cam}"] > 0
    assert load_policy(tmp_path / "run" / "policy.pt").config.localization


def test_training_on_demonstrations_without_labels_says_so(labelled, tmp_path):
    import shutil

    copy = tmp_path / "old"
    shutil.copytree(labelled, copy)
    for path in copy.rglob("*.hdf5"):
        with h5py.File(path, "r+") as f:
            del f["labels"]
    with pytest.raises(ValueError, match=r"have none \(/labels/objects\).*Re-collect"):
        Trainer(train_cfg(copy, tmp_path / "run"))
    # a policy without the head trains on them as before
    assert Trainer(train_cfg(copy, tmp_path / "plain", policy=TINY, steps=1)).run()["step"] == 1
