"""The PyBullet dual-arm surgical envs: specs, determinism, safety, grasping, experts, rendering."""
import functools
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate
from tensordict import TensorDict
from torchrl.envs import ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from tdhd_rl import keys
from tdhd_rl.envs import STATE_LAYOUT, TASKS, make_env, make_expert
from tdhd_rl.envs.tasks.needle import stage_success
from tdhd_rl.transforms import ChunkExecutor

TASK_NAMES = sorted(TASKS)
CONF = str(Path(__file__).resolve().parents[1] / "conf")


def rollout_expert(env, steps, render=False):
    expert = make_expert(env)

    def policy(td):
        td = expert(td)
        if not render:
            td.set(keys.RENDER, torch.tensor(False))
        return td

    return env.rollout(steps, policy)


@pytest.mark.parametrize("name", TASK_NAMES)
def test_check_env_specs(name):
    env = make_env(name, seed=0)
    check_env_specs(env, seed=0)
    env.close()


def test_check_env_specs_privileged_and_serial():
    env = SerialEnv(2, [functools.partial(make_env, "needle_pick", privileged=True, seed=i) for i in range(2)])
    check_env_specs(env, seed=0)
    env.close()


@pytest.mark.slow
@pytest.mark.parametrize("name", TASK_NAMES)
@pytest.mark.parametrize("cls", [SerialEnv, ParallelEnv])
def test_check_env_specs_batched_every_task(name, cls):
    env = cls(2, [functools.partial(make_env, name, seed=i) for i in range(2)])
    try:
        check_env_specs(env, seed=0)
    finally:
        env.close()


def test_parallel_env_specs():
    env = ParallelEnv(2, [functools.partial(make_env, "needle_reach", seed=i) for i in range(2)])
    try:
        check_env_specs(env, seed=0)
    finally:
        env.close()


def test_observation_layout():
    env = make_env("needle_reach", image_size=(32, 48), seed=0)
    td = env.reset()
    for cam in keys.CAMERAS:
        image = td[keys.camera_key(cam)]
        assert image.dtype == torch.uint8 and image.shape == (3, 32, 48)
        assert image.float().std() > 0  # something was drawn
    depth = td[keys.depth_key(keys.EXTERIOR)]
    assert depth.shape == (1, 32, 48) and 0.05 < depth.min() < depth.max() < 2.0  # metres
    torch.testing.assert_close(td[keys.STATE], torch.cat([td[k] for k, _ in STATE_LAYOUT], -1))
    assert td[keys.INSTRUCTION] == "move the left instrument to the needle midpoint"
    assert keys.PRIVILEGED not in td.keys()  # only when asked for
    env.close()


CHECKPOINTS = Path(__file__).resolve().parents[1] / "checkpoints"
#: the token ids the envs used to publish beside the instruction text
TOKENS = (keys.OBSERVATION, "instruction_tokens")


def policy_reads(policy, text: str) -> list[str]:
    """The words the policy's own tokenizer reads in ``text`` (what its embedding sees)."""
    ids = policy.tokenizer.encode(text, strict=True)
    return [policy.tokenizer.words[i - 2] for i in ids.tolist() if i >= 2]


@pytest.mark.parametrize("suite", ["needle", "tissue"])
def test_no_second_tokenization_beside_the_instruction(suite):
    """The envs published word ids from a global vocabulary the shipped checkpoints do not share
    (a policy fed them read other words); the policy tokenizes the instruction text itself."""
    from tdhd_rl.modules import load_policy

    policy = load_policy(CHECKPOINTS / f"pi0_{suite}.pt")
    env = make_env(f"{suite}_reach", seed=0)
    td = env.reset()
    text = td[keys.INSTRUCTION]
    published = td.get(TOKENS, None)
    assert published is None or torch.equal(published, torch.from_numpy(policy.tokenizer.encode(text))), (
        f"the env's tokens {published.tolist()} are not the checkpoint's encoding of {text!r}"
    )
    assert TOKENS not in env.observation_spec.keys(True)
    assert policy_reads(policy, text) == policy.tokenizer.split(text)
    env.close()


def test_same_seed_same_trajectory():
    runs = []
    for _ in range(2):
        env = make_env("needle_pick", privileged=True, seed=7)
        runs.append(rollout_expert(env, 20, render=True))
        env.close()
    a, b = runs
    torch.testing.assert_close(a["next", keys.STATE], b["next", keys.STATE])
    assert torch.equal(a["next", keys.camera_key(keys.EXTERIOR)], b["next", keys.camera_key(keys.EXTERIOR)])
    env = make_env("needle_pick", privileged=True, seed=8)
    c = rollout_expert(env, 20)
    env.close()
    assert not torch.allclose(a[keys.STATE][0], c[keys.STATE][0])


class TestBadActions:
    def setup_method(self):
        self.env = make_env("needle_reach", seed=0)
        self.td = self.env.reset()

    def teardown_method(self):
        self.env.close()

    def sim_state(self):
        scene = self.env.scene
        return np.concatenate([scene.arm_joints(s) for s in ("left", "right")] + [scene.needle_pose()[0]])

    @pytest.mark.parametrize(
        "action, match",
        [
            (torch.full((14,), float("nan")), "non-finite"),
            (torch.tensor([0.0] * 13 + [float("inf")]), "non-finite"),
            (torch.zeros(13), r"shape \(14,\), got \(13,\)"),
            (torch.zeros(2, 14), r"shape \(14,\)"),
        ],
    )
    def test_rejected_and_sim_untouched(self, action, match):
        before = self.sim_state()
        with pytest.raises(ValueError, match=match):
            if action.shape == (14,):
                self.td.set("action", action)
                self.env.step(self.td)
            else:  # a wrongly shaped action cannot be set on the env's tensordict: call _step
                self.env._step(TensorDict({"action": action}, batch_size=[]))
        np.testing.assert_array_equal(before, self.sim_state())
        assert self.env._steps == 0


def test_safety_layer_clamps_and_reports():
    env = make_env("needle_reach", seed=0)
    td = env.reset()
    tcp = td[keys.TCP_POSE][:3]
    action = torch.cat([td[keys.TCP_POSE][:6], torch.tensor([0.5]), td[keys.TCP_POSE][6:], torch.tensor([0.5])])
    action[0:3] = torch.tensor([0.5, 0.0, 0.5])  # outside the box and far away
    td["action"] = action
    out = env.step(td)["next"]
    assert bool(out["safety", "workspace"]) and bool(out["safety", "velocity"])
    moved = (out[keys.TCP_POSE][:3] - tcp).norm().item()
    assert moved <= env.scene.cfg.max_speed / env.scene.cfg.control_hz + 1e-3
    env.close()


def test_render_only_where_asked():
    env = make_env("needle_reach", seed=0)
    td = env.reset()
    count = env.render_count
    frame = td[keys.camera_key(keys.LEFT_WRIST)].clone()
    hold = torch.cat([td[keys.TCP_POSE][:6], torch.tensor([0.5]), td[keys.TCP_POSE][6:], torch.tensor([0.5])])
    hold[2] += 0.01
    for _ in range(3):
        td["action"] = hold
        td[keys.RENDER] = torch.tensor(False)
        td = env.step_mdp(env.step(td))
    assert env.render_count == count
    assert torch.equal(td[keys.camera_key(keys.LEFT_WRIST)], frame)  # stale frame kept
    td["action"] = hold
    td[keys.RENDER] = torch.tensor(True)
    env.step(td)
    assert env.render_count == count + 1
    env.close()


def hold_chunk(td, horizon: int) -> torch.Tensor:
    """A ``[horizon, 14]`` chunk that holds both TCPs where ``td`` measures them, jaws half open."""
    base = td[keys.TCP_POSE]
    return torch.cat([base[:6], torch.tensor([0.5]), base[6:], torch.tensor([0.5])]).repeat(horizon, 1)


def test_chunk_executor_renders_once_per_chunk():
    env = TransformedEnv(make_env("needle_reach", seed=0), ChunkExecutor(horizon=10))
    td = env.reset()
    count = env.base_env.render_count
    td[keys.CHUNK], td[keys.EXEC_LEN] = hold_chunk(td, 10), torch.tensor(7)
    out = env.step(td)
    assert out["next", keys.EXEC_STEPS].item() == 7
    assert env.base_env.render_count == count + 1
    env.close()


@pytest.mark.parametrize("name", ["needle_reach", "needle_pick", "needle_regrasp", "needle"])
def test_expert_solves_the_task(name):
    for seed in range(2):
        env = make_env(name, privileged=True, seed=seed)
        rollout = rollout_expert(env, env.max_steps)
        final = env.stages[-1]
        assert bool(rollout["next", keys.SUCCESS, final].any()), (name, seed)
        assert bool(rollout["next", keys.TERMINATED][-1])
        assert rollout["next", keys.REWARD].sum().item() == 1.0
        env.close()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_needle_pick_expert_lifts_once_the_jaws_have_closed(seed):
    """The grasp attaches when both jaws touch the wire, two to three steps into the closure; the
    expert then holds still until the jaws have closed and only then lifts, so that a chunk that
    times the closure a step or two off (open loop) still closes at the wire, not above it."""
    env = make_env("needle_pick", privileged=True, seed=seed)
    rollout = rollout_expert(env, env.max_steps)
    action = rollout["action"].numpy()
    jaw = rollout[keys.PRIVILEGED, "jaw_left"].numpy().mean(-1)  # measured before each action
    closing = int(np.argmax(action[:, 6] < 0.2))
    lifted = closing + int(np.argmax(action[closing:, 2] > action[closing, 2] + 0.0005))
    assert lifted > closing, "the expert never lifted"
    assert jaw[lifted] < 0.05, (closing, lifted, jaw[closing:lifted + 1].round(2))
    assert bool(rollout["next", keys.SUCCESS, "pick"].any())
    env.close()


def test_suite_reports_stages_in_order():
    env = make_env("needle", privileged=True, seed=3)
    rollout = rollout_expert(env, env.max_steps)
    first = {s: int(rollout["next", keys.SUCCESS, s].squeeze(-1).float().argmax()) for s in env.stages}
    assert first["reach"] < first["pick"] < first["regrasp"]
    stage = rollout["next", keys.STAGE]
    assert stage[0] == 0 and stage[-1] == 2 and bool((stage.diff() >= 0).all())
    assert rollout["next", keys.INSTRUCTION][-1] == "hand the needle over to the right instrument"
    env.close()


def test_subtasks_start_from_their_predecessor_state():
    env = make_env("needle_pick", seed=0)
    env.reset()
    assert stage_success("reach", env.scene, env._reference)
    env.close()
    env = make_env("needle_regrasp", seed=0)
    env.reset()
    assert env.scene.grasped("left") and not env.scene.grasped("right")
    assert stage_success("pick", env.scene, env._reference)
    env.close()


def test_misaligned_jaws_do_not_grasp():
    env = make_env("needle_pick", privileged=True, seed=0)
    td = env.reset()
    scene = env.scene
    # turn the jaws a quarter turn about the tool axis: closing along the wire, not across it
    from tdhd_rl.envs.geometry import quat_from_rotvec, quat_mul, tool_rotvec

    tcp = td[keys.TCP_POSE]
    quat = scene.tcp_pose("left")[1]
    turned = quat_mul(quat_from_rotvec(np.array([0.0, 0.0, np.pi / 2])), quat)
    action = torch.cat([tcp[:3], torch.tensor(tool_rotvec(turned), dtype=torch.float32), torch.tensor([0.55]),
                        tcp[6:], torch.tensor([0.5])])
    for _ in range(40):
        td["action"] = action
        td = env.step_mdp(env.step(td))
    action[6] = 0.0
    for _ in range(20):
        td["action"] = action
        td = env.step_mdp(env.step(td))
    assert not scene.grasped("left")
    env.close()


def grasp_tilt_after_hold(t, seed=0, hold_steps=45):
    """Pick the needle at arc parameter ``t``, hold it still, return its tilt [deg]."""
    from tdhd_rl.envs.tasks.needle import needle_frame

    env = make_env("needle_pick", privileged=True, seed=seed)
    env.reset()
    env._style_t = (t, env._style_t[1])  # where the expert grasps
    td = env._observation({s: False for s in env.stages}, {})
    rollout = env.rollout(env.max_steps, make_expert(env), auto_reset=False, tensordict=td)
    assert bool(rollout["next", keys.SUCCESS, "pick"].any())
    for _ in range(hold_steps):
        env.scene.set_target("left", dict(env.scene.targets["left"]))
        env.scene.step_physics()
    normal = needle_frame(env.scene)["normal"]
    tilt = float(np.degrees(np.arccos(np.clip(np.dot(normal, env._reference["normal"]), -1, 1))))
    env.close()
    return tilt


def test_off_centre_grasp_slips_a_centred_one_holds():
    # gravity out-torques the grip about the jaw axis when the grasp is far from the centre
    # of mass: the needle swings in the jaws; a grasp at the midpoint stays put
    assert grasp_tilt_after_hold(0.0) < 3.0
    assert grasp_tilt_after_hold(1.0) > 20.0


def test_make_env_and_expert_errors():
    with pytest.raises(ValueError, match="unknown env 'needle_sew'"):
        make_env("needle_sew")
    env = make_env("needle_reach")
    with pytest.raises(ValueError, match="privileged=True"):
        make_expert(env)
    env.close()
    with pytest.raises(ValueError, match="image_size"):
        make_env("needle_reach", image_size=(4, 4))
    with pytest.raises(ValueError, match="Disturbances"):
        make_env("needle_reach", disturbances={"wind": 1.0})


@pytest.mark.parametrize("name", TASK_NAMES)
def test_hydra_env_configs(name):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose(overrides=[f"+env={name}", "+disturbances=eval", "env.seed=0"])
    assert cfg.env.disturbances.needle_slip > 0
    env = instantiate(cfg.env, _convert_="all")
    assert env.spec_task.name == name and env.disturbances.latency == 1
    env.close()


def test_disturbances_run():
    env = make_env("needle", privileged=True, seed=0, disturbances=dict(
        needle_slip=0.05, phantom_shift=0.004, actuation_noise=0.0005, camera_jitter=0.005, latency=2))
    rollout = rollout_expert(env, 120, render=True)
    assert rollout.shape[0] > 0
    env.close()


def _eval_disturbances() -> dict:
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose(overrides=["+env=needle", "+disturbances=eval"])
    return dict(cfg.env.disturbances)


def test_setpoint_under_latency_is_the_newest_command():
    """Under control latency the privileged setpoint is the command still in flight, so an
    expert planning from it keeps its speed (from the applied target it moved at half speed)."""
    for latency in (0, 2):
        env = make_env("needle_reach", privileged=True, seed=0, disturbances=dict(latency=latency))
        td = make_expert(env)(env.reset())
        applied = env.scene.targets["left"]["pos"].copy()
        action = td[keys.ACTION]
        td.set(keys.RENDER, torch.tensor(False))
        out = env.step(td)["next"]
        setpoint = out[keys.PRIVILEGED, "target_left_pos"].numpy()
        if latency:  # nothing applied yet: the arm holds, the setpoint is the command sent
            np.testing.assert_allclose(env.scene.targets["left"]["pos"], applied)
            np.testing.assert_allclose(setpoint, action[:3].double().numpy())
        else:
            np.testing.assert_allclose(setpoint, env.scene.targets["left"]["pos"])
        env.close()


@pytest.mark.parametrize(("task", "seed"), [("needle_reach", 32), ("needle_reach", 34), ("needle_regrasp", 0),
                                            ("needle_regrasp", 1), ("needle_regrasp", 2)])
def test_needle_experts_under_the_evaluation_disturbances(task, seed):
    """Seeds the experts failed under +disturbances=eval: the reach ran out of its 150 steps at
    half speed (latency), the regrasp's right arm waited at home until the handover and then
    hovered 1 mm off its close tolerance while the held needle swayed."""
    env = make_env(task, privileged=True, seed=seed, disturbances=_eval_disturbances())
    rollout = rollout_expert(env, env.max_steps)
    assert bool(rollout["next", keys.SUCCESS, env.stages[-1]].any()), (task, seed, rollout.shape[0])
    env.close()


def test_an_episode_depends_on_its_seed_only():
    # the same seed after other episodes gives the same trajectory as in a fresh env
    fresh = make_env("needle_pick", privileged=True, seed=5)
    a = rollout_expert(fresh, 30)
    fresh.close()
    used = make_env("needle_pick", privileged=True, seed=1)
    rollout_expert(used, used.max_steps)
    used.set_seed(5)
    b = rollout_expert(used, 30)
    used.close()
    assert torch.equal(a["next", keys.STATE], b["next", keys.STATE])
