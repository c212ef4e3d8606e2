"""HDF5 episodes and the collection app: layout, atomicity, resume, corrupt files."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from tdhd_rl import keys
from tdhd_rl.collect import run
from tdhd_rl.data import CorruptEpisodeError, episode_from_rollout, is_complete, read_episode, write_episode
from tdhd_rl.envs import make_env, make_expert
from tests.test_policy import TOKENIZER

ROOT = Path(__file__).resolve().parents[1]


def small_cfg(out_dir, **overrides):
    cfg = dict(suite="needle", tasks=["needle_reach", "needle_pick"], episodes_per_task=2, train_fraction=0.5,
               out_dir=str(out_dir), image_size=[16, 16], seed=0, max_attempts=3, workers=1)
    cfg.update(overrides)
    return cfg


@pytest.fixture(scope="module")
def episode():
    env = make_env("needle_pick", privileged=True, image_size=(16, 24), seed=0)
    rollout = env.rollout(env.max_steps, make_expert(env))
    env.close()
    return rollout, episode_from_rollout(rollout, ("pick",))


def test_aloha_layout_and_round_trip(tmp_path, episode):
    rollout, ep = episode
    path = write_episode(tmp_path / "episode_0.hdf5", ep, attrs=dict(task="needle_pick", seed=0, split="train"))
    T = rollout.shape[0]
    with h5py.File(path) as f:
        assert f.attrs["sim"] and f.attrs["task"] == "needle_pick"
        assert f["observations/images/exterior"].shape == (T, 16, 24, 3)
        assert f["observations/images/exterior"].dtype == np.uint8
        assert f["observations/images/exterior"].chunks == (1, 16, 24, 3)
        assert f["observations/images/exterior"].compression == "gzip"
        assert f["observations/qpos"].shape == (T, 14) and f["action"].shape == (T, 14)
        np.testing.assert_allclose(np.diff(f["timestamps"][()]), 1 / 30)
    td = read_episode(path)
    assert td.shape == (T,)
    assert torch.equal(td[keys.camera_key(keys.EXTERIOR)], rollout[keys.camera_key(keys.EXTERIOR)])
    torch.testing.assert_close(td[keys.ACTION], rollout[keys.ACTION])
    torch.testing.assert_close(td[keys.STATE], rollout[keys.STATE])
    assert bool(td["next", keys.SUCCESS, "pick"][-1]) and bool(td["next", keys.DONE][-1])
    assert td[keys.INSTRUCTION][0] == rollout[keys.INSTRUCTION][0]
    # qpos: 6 left joints, left jaw, 6 right joints, right jaw
    torch.testing.assert_close(td[keys.OBSERVATION, "qpos"][:, :6], rollout[keys.JOINT_POS][:, :6])


def test_array_attributes_read_back_as_lists(tmp_path, episode):
    # a whole-suite episode (task "needle") records its three stages: an array attribute
    stages = ("reach", "pick", "regrasp")
    path = write_episode(tmp_path / "episode_0.hdf5", episode[1], attrs=dict(task="needle", stages=list(stages), seed=3))
    meta = read_episode(path)["meta"]
    assert meta["stages"] == list(stages) and meta["seed"] == 3 and meta["task"] == "needle"
    path = write_episode(tmp_path / "episode_1.hdf5", episode[1], attrs=dict(task="needle_pick", stages=["pick"]))
    assert read_episode(path)["meta"]["stages"] == "pick"  # one stage reads as before: a string


def test_corrupt_and_truncated_files_are_named(tmp_path, episode):
    path = write_episode(tmp_path / "episode_0.hdf5", episode[1], attrs=dict(task="needle_pick"))
    data = path.read_bytes()
    truncated = tmp_path / "episode_1.hdf5"
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(CorruptEpisodeError, match="episode_1.hdf5"):
        read_episode(truncated)
    garbage = tmp_path / "episode_2.hdf5"
    garbage.write_bytes(b"not hdf5 at all")
    with pytest.raises(CorruptEpisodeError, match="episode_2.hdf5"):
        read_episode(garbage)
    assert not is_complete(truncated) and not is_complete(garbage) and is_complete(path)


def test_collect_keeps_successes_with_splits_and_resumes(tmp_path):
    summary = run(small_cfg(tmp_path))
    for task in ("needle_reach", "needle_pick"):
        files = sorted((tmp_path / task).glob("episode_*.hdf5"))
        assert len(files) == 2
        splits = [read_episode(f).get_non_tensor("meta")["split"] for f in files]
        assert splits == ["train", "test"]
        for f in files:
            assert bool(read_episode(f)["next", keys.SUCCESS, task.split("_")[1]].any())
        assert summary["tasks"][task]["on_disk"] == 2 and summary["tasks"][task]["attempts"] >= 2
    # a second run finds everything done; a deleted file and a stray temporary are redone/removed
    mtime = (tmp_path / "needle_reach" / "episode_0.hdf5").stat().st_mtime_ns
    (tmp_path / "needle_pick" / "episode_1.hdf5").unlink()
    (tmp_path / "needle_pick" / ".episode_1.abc.tmp").write_bytes(b"partial")
    again = run(small_cfg(tmp_path))
    assert again["tasks"]["needle_pick"]["on_disk"] == 2
    assert (tmp_path / "needle_reach" / "episode_0.hdf5").stat().st_mtime_ns == mtime  # untouched
    assert not list((tmp_path / "needle_pick").glob("*.tmp"))
    assert json.loads((tmp_path / "collection.json").read_text())["tasks"]["needle_pick"]["on_disk"] == 2


def test_collect_exports_lerobot(tmp_path):
    from torchrl.data.datasets.lerobot import LeRobotExperienceReplay

    run(small_cfg(tmp_path / "demos", tasks=["needle_reach"], export_lerobot=str(tmp_path / "lerobot")))
    train = LeRobotExperienceReplay("tdhd_rl/needle_train", root=tmp_path / "lerobot", download=False)
    test = LeRobotExperienceReplay("tdhd_rl/needle_test", root=tmp_path / "lerobot", download=False)
    frames = [read_episode(p).shape[0] for p in sorted((tmp_path / "demos" / "needle_reach").glob("*.hdf5"))]
    assert len(train) + len(test) == sum(frames)
    assert train[:]["language_instruction"][0] == "move the left instrument to the needle midpoint"


def test_same_seed_same_episode(tmp_path):
    run(small_cfg(tmp_path / "a", tasks=["needle_reach"], episodes_per_task=1))
    run(small_cfg(tmp_path / "b", tasks=["needle_reach"], episodes_per_task=1))
    a = read_episode(tmp_path / "a" / "needle_reach" / "episode_0.hdf5")
    b = read_episode(tmp_path / "b" / "needle_reach" / "episode_0.hdf5")
    assert torch.equal(a[keys.ACTION], b[keys.ACTION])


def test_perturbed_demonstrations_keep_the_expert_label(tmp_path):
    # DART-style: the env executes offset targets, the file's /action is the expert's own
    # action and /applied_action what was executed; a pick then starts off the reach's end
    perturb = dict(rate=0.1, scale=0.003, start_steps=2)
    run(small_cfg(tmp_path / "p", tasks=["needle_pick"], episodes_per_task=1, perturb=perturb))
    run(small_cfg(tmp_path / "c", tasks=["needle_pick"], episodes_per_task=1))
    p = read_episode(tmp_path / "p" / "needle_pick" / "episode_0.hdf5")
    c = read_episode(tmp_path / "c" / "needle_pick" / "episode_0.hdf5")
    assert "applied_action" not in c.keys()
    offset = (p["applied_action"] - p[keys.ACTION]).view(-1, 2, 7)[..., :3]
    moved = offset.norm(dim=-1) > 0
    assert bool(moved[:2].any(-1).all())  # every step of the start burst
    assert bool((offset[..., 2] >= 0).all())  # never into the pad
    jaw_cmd = p[keys.ACTION].view(-1, 2, 7)[..., 6]
    assert not bool((moved & (jaw_cmd < 0.25)).any())  # arms that hold are left alone
    assert p.shape[0] > c.shape[0]  # the expert had to recover
    meta = p.get_non_tensor("meta")
    assert meta["perturb_rate"] == 0.1 and meta["perturb_start_steps"] == 2


def test_policy_takeover_drives_then_hands_over_to_the_expert():
    from tdhd_rl.envs import PolicyTakeover

    env = make_env("needle_reach", privileged=True, image_size=(16, 16), seed=3)
    expert = make_expert(env)
    calls = []

    def chunk_policy(td):
        # the expert's action now, then 1 mm further along x at every chunk step
        calls.append(td[keys.STATE].clone())
        chunk = expert(td.clone())[keys.ACTION].expand(8, 14).clone()
        chunk[:, 0] += 0.001 * torch.arange(8)
        return td.set(keys.CHUNK, chunk)

    policy = PolicyTakeover(expert, chunk_policy, takeover_step=5, execute=3)
    rollout = env.rollout(12, policy, break_when_any_done=False)
    assert rollout[keys.EXPERT_DRIVING].tolist() == [False] * 5 + [True] * 7
    assert len(calls) == 2  # a chunk at step 0 and one at step 3
    x = rollout[keys.ACTION][:5, 0]
    torch.testing.assert_close(x[1:3] - x[0], torch.tensor([0.001, 0.002]))  # chunk steps 0, 1, 2 ...
    torch.testing.assert_close(x[4] - x[3], torch.tensor(0.001))             # ... then 0, 1 of the next
    for t in range(5, 12):  # from the takeover on: the expert's action on the state it sees
        torch.testing.assert_close(rollout[keys.ACTION][t], expert(rollout[t].clone())[keys.ACTION])
    env.close()
    with pytest.raises(ValueError, match="execute must be an integer >= 1, got 0"):
        PolicyTakeover(expert, chunk_policy, takeover_step=5, execute=0)


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory, tiny_policy_config):
    from tdhd_rl.modules import make_policy, save_policy

    tiny = tiny_policy_config(delta_action_dims=[0, 1, 2, 7, 8, 9], delta_state_dims=[12, 13, 14, 18, 19, 20])
    return str(save_policy(make_policy(tiny, tokenizer=TOKENIZER, seed=0), tmp_path_factory.mktemp("ckpt") / "policy.pt"))


def test_takeover_demonstrations_keep_only_the_experts_part(tmp_path, tiny_checkpoint):
    clean = tmp_path / "clean"
    run(small_cfg(clean, tasks=["needle_reach"], episodes_per_task=1))
    # takeover at step 0: the policy never drives, so the episode is the clean one
    at0 = tmp_path / "at0"
    run(small_cfg(at0, tasks=["needle_reach"], episodes_per_task=1,
                  takeover=dict(checkpoint=tiny_checkpoint, max_step=0, execute=4)))
    a = read_episode(clean / "needle_reach" / "episode_0.hdf5")
    b = read_episode(at0 / "needle_reach" / "episode_0.hdf5")
    assert torch.equal(a[keys.ACTION], b[keys.ACTION])
    assert b.get_non_tensor("meta")["takeover_step"] == 0
    # later takeovers: the file starts at the policy's state and ends in the expert's success
    late = tmp_path / "late"
    summary = run(small_cfg(late, tasks=["needle_reach", "needle_pick"], episodes_per_task=2,
                            takeover=dict(checkpoint=tiny_checkpoint, max_step={"needle_reach": 12, "needle_pick": 3}, execute=4)))
    for task, limit in (("needle_reach", 12), ("needle_pick", 3)):
        assert summary["tasks"][task]["on_disk"] == 2
        for i in range(2):
            ep = read_episode(late / task / f"episode_{i}.hdf5")
            meta = ep.get_non_tensor("meta")
            assert 0 <= meta["takeover_step"] <= limit and meta["takeover_execute"] == 4
            assert meta["takeover_checkpoint"] == tiny_checkpoint
            assert bool(ep["next", keys.SUCCESS, task.split("_")[1]][-1])
    starts = [read_episode(late / "needle_reach" / f"episode_{i}.hdf5") for i in range(2)]
    moved = [ep for ep in starts if ep.get_non_tensor("meta")["takeover_step"] > 0]
    assert moved, "no episode drew a takeover step > 0"
    for ep in moved:  # the untrained policy moved the instruments off the reset pose
        assert not torch.allclose(ep[keys.STATE][0], a[keys.STATE][0])


@pytest.mark.parametrize("takeover, match", [
    (dict(checkpoint="missing.pt"), "takeover.checkpoint missing.pt does not exist"),
    (dict(execute=0), "takeover.execute must be a positive integer, got 0"),
    (dict(max_step={"needle_reach": 10}), "takeover.max_step has no entry for task 'needle_pick'"),
    (dict(max_step=-1), "takeover.max_step for needle_reach must be a non-negative integer, got -1"),
])
def test_invalid_takeover_fails_before_any_work(tmp_path, tiny_checkpoint, takeover, match):
    with pytest.raises((ValueError, FileNotFoundError), match=match):
        run(small_cfg(tmp_path, takeover={"checkpoint": tiny_checkpoint, **takeover}))
    with pytest.raises(ValueError, match="choose one way"):
        run(small_cfg(tmp_path, takeover={"checkpoint": tiny_checkpoint}, perturb=dict(rate=0.1)))
    assert not (tmp_path / "needle_reach").exists()


@pytest.mark.parametrize("overrides, match", [
    (dict(perturb=dict(rate=1.5)), "perturb.rate"),
    (dict(perturb=dict(rate=0.1, scale=-1.0)), "perturb.scale"),
    (dict(perturb=dict(start_steps=-2)), "perturb.start_steps"),
    (dict(episodes_per_task=0), "episodes_per_task"),
    (dict(train_fraction=1.5), "train_fraction"),
    (dict(tasks=["needle_sew"]), "needle_sew"),
    (dict(workers=0), "workers"),
])
def test_invalid_config_fails_before_any_work(tmp_path, overrides, match):
    with pytest.raises(ValueError, match=match):
        run(small_cfg(tmp_path, **overrides))
    assert not (tmp_path / "needle_reach").exists()


@pytest.mark.slow
def test_kill_9_leaves_no_corrupt_file_and_rerun_completes(tmp_path):
    args = [sys.executable, "-m", "tdhd_rl.collect", f"out_dir={tmp_path}", "episodes_per_task=6",
            "tasks=[needle_reach]", "image_size=[16,16]", "workers=1"]
    proc = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 120
    while time.time() < deadline and len(list((tmp_path / "needle_reach").glob("episode_*.hdf5"))) < 2:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    files = list((tmp_path / "needle_reach").glob("episode_*.hdf5"))
    assert 2 <= len(files) < 6
    assert all(is_complete(f) for f in files)  # no half-written file under a final name
    subprocess.run(args, cwd=ROOT, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    files = sorted((tmp_path / "needle_reach").glob("episode_*.hdf5"))
    assert len(files) == 6 and all(is_complete(f) for f in files)
    assert not list((tmp_path / "needle_reach").glob("*.tmp"))


def test_collect_refuses_to_extend_a_collection_with_another_split(tmp_path):
    """A collection's train/test split follows episodes_per_task (the first train_fraction of
    the indices train): extended to more episodes, the episodes already on disk would keep the
    old count's split and the collection would differ from a fresh one of the same size."""
    run(small_cfg(tmp_path, tasks=["needle_reach"], episodes_per_task=2))
    with pytest.raises(ValueError, match=r"episodes_per_task=4.*episodes_per_task=2"):
        run(small_cfg(tmp_path, tasks=["needle_reach"], episodes_per_task=4))
    with pytest.raises(ValueError, match=r"train_fraction=0\.8.*train_fraction=0\.5"):
        run(small_cfg(tmp_path, tasks=["needle_reach"], train_fraction=0.8))
    assert len(list((tmp_path / "needle_reach").glob("episode_*.hdf5"))) == 2  # nothing written
