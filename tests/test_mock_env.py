"""The mock dual-arm env the tests and docs rely on."""
import pytest
import torch
from torchrl.envs import SerialEnv
from torchrl.envs.utils import check_env_specs

from tdhd_rl import keys
from tdhd_rl.testing import STATE_LAYOUT, MockDualArmEnv, StandInChunkPolicy


@pytest.mark.parametrize("batch_size", [(), (3,), (2, 2)])
def test_specs(batch_size):
    check_env_specs(MockDualArmEnv(batch_size=batch_size, max_steps=20), seed=0)


def test_serial_env_specs():
    env = SerialEnv(2, lambda: MockDualArmEnv(max_steps=20))
    check_env_specs(env, seed=0)
    env.close()


def test_observation_layout():
    td = MockDualArmEnv(batch_size=[2], image_size=8).reset()
    parts = torch.cat([td[key] for key, _ in STATE_LAYOUT], dim=-1)
    torch.testing.assert_close(td[keys.STATE], parts)
    assert td[keys.camera_key(keys.EXTERIOR)].shape == (2, 3, 8, 8)
    assert td[keys.depth_key(keys.EXTERIOR)].shape == (2, 1, 8, 8)
    assert td[keys.INSTRUCTION][0] == "reach the target with the left instrument"


def test_seeded_resets_are_reproducible():
    a, b = MockDualArmEnv(batch_size=[2], seed=3).reset(), MockDualArmEnv(batch_size=[2], seed=3).reset()
    torch.testing.assert_close(a[keys.STATE], b[keys.STATE])
    c = MockDualArmEnv(batch_size=[2], seed=4).reset()
    assert not torch.allclose(a[keys.STATE], c[keys.STATE])


def test_clamps_are_reported():
    env = MockDualArmEnv(batch_size=[2], max_speed=0.05)
    td = env.reset()
    action = torch.zeros(2, 14)
    action[0, 0] = 3.0  # outside the workspace and far
    td["action"] = action
    out = env.step(td)["next"]
    assert out["safety", "workspace"].squeeze(-1).tolist() == [True, False]
    assert bool(out["safety", "velocity"][0])
    assert (out[keys.TCP_POSE][0, 0] - td[keys.TCP_POSE][0, 0]).abs().item() == pytest.approx(0.05, abs=1e-6)


def test_the_stand_in_plan_solves_the_task():
    env = MockDualArmEnv(batch_size=[4], seed=0, max_steps=200)
    policy = StandInChunkPolicy(horizon=60, base=0.0)
    td = env.reset()
    chunk = policy.plan(td[keys.TCP_POSE], td[(keys.PRIVILEGED, "target")])
    grasped = torch.zeros(4, dtype=torch.bool)
    for i in range(60):
        td["action"] = chunk[:, i]
        td = env.step(td)
        grasped |= td["next", "success", "grasp"].squeeze(-1)
        td = env.step_mdp(td)
    assert bool(grasped.all())


def test_stand_in_policy_is_deterministic_given_its_seed():
    td = MockDualArmEnv(batch_size=[2], seed=0).reset()
    a = StandInChunkPolicy(horizon=10, seed=5)(td.clone())
    b = StandInChunkPolicy(horizon=10, seed=5)(td.clone())
    assert torch.equal(a[keys.SAMPLES], b[keys.SAMPLES])
    noise = a[keys.NOISE]
    torch.testing.assert_close((noise[:, 1] - noise[:, 0]).std(), torch.tensor(0.1), atol=0.02, rtol=0)


@pytest.mark.parametrize("kwargs", [dict(image_size=2), dict(max_steps=0), dict(max_speed=0.0), dict(target_drift=-1.0)])
def test_constructor_validation(kwargs):
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        MockDualArmEnv(**kwargs)
