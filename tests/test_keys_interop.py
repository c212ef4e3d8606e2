"""Our keys are torchrl's canonical VLA keys: torchrl's VLA pieces work with ours."""
import pytest
import torch
from tensordict import TensorDict
from torchrl.data.vla import schema, validate_vla_tensordict
from torchrl.envs import TransformedEnv
from torchrl.envs.transforms import ActionChunkTransform, MultiAction

from tdhd_rl import keys
from tdhd_rl.testing import MockDualArmEnv


def test_canonical_keys_are_torchrl_s():
    assert keys.CHUNK == schema.ACTION_CHUNK_KEY == ("vla_action", "chunk")
    assert keys.STATE == schema.STATE_KEY == ("observation", "state")
    assert keys.IMAGE == schema.IMAGE_KEY
    assert keys.INSTRUCTION == schema.INSTRUCTION_KEY == "language_instruction"
    assert keys.ACTION_IS_PAD == schema.ACTION_IS_PAD_KEY
    assert keys.SAMPLES == ("vla_action", "samples")
    assert keys.camera_key("left_wrist") == ("observation", "image", "left_wrist")


def test_every_key_constant_is_a_str_or_tuple_of_str():
    for name in keys.__all__:
        value = getattr(keys, name)
        if callable(value) or name == "CAMERAS":
            continue
        if name == "POLICY_INTERNALS":  # a group of keys
            assert all(isinstance(k, tuple) and all(isinstance(p, str) for p in k) for k in value), name
            continue
        assert isinstance(value, str) or all(isinstance(p, str) for p in value), name


def test_mock_env_observations_validate_against_torchrl_schema():
    td = MockDualArmEnv(batch_size=[2]).reset()
    assert validate_vla_tensordict(td, require_action=False) == []
    for cam in keys.CAMERAS:
        image = td[keys.camera_key(cam)]
        assert image.dtype == torch.uint8 and image.shape[-3] == 3


def test_multiaction_from_vla_executes_our_chunk_key():
    env = TransformedEnv(MockDualArmEnv(batch_size=[2], seed=0), MultiAction.from_vla(stack_rewards=False))
    td = env.reset()
    td[keys.CHUNK] = torch.zeros(2, 5, 14)
    env.step(td)
    assert env.base_env._steps.tolist() == [5, 5]


def test_action_chunk_transform_builds_our_chunk_targets():
    actions = torch.arange(6.0).view(1, 6, 1).expand(1, 6, 14)
    td = ActionChunkTransform(chunk_size=4)(TensorDict({keys.ACTION: actions}, [1, 6]))
    assert td[keys.CHUNK].shape == (1, 6, 4, 14)
    assert td[keys.ACTION_IS_PAD][0, -1].tolist() == [False, True, True, True]


@pytest.mark.parametrize("name", ["ChunkExecutor", "FixedHorizon", "TDHDTransform", "select_horizon", "trajectory_divergence"])
def test_public_imports(name):
    import tdhd_rl
    import tdhd_rl.transforms as transforms

    assert getattr(transforms, name) is getattr(tdhd_rl, name)
