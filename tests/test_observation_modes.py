"""Observation modes image | state | image+state: the tracker model (noise, dropout, latency,
refresh at render steps), no camera in state mode, specs serial and parallel, the tracked state
in the demonstrations and the dataset, and the hardware env's ObjectTracker (docs/envs.md,
"Observation modes")."""
import functools
import json
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate
from torchrl.envs import ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from tdhd_rl import keys
from tdhd_rl.collect import run
from tdhd_rl.data import episode_from_rollout, read_episode, write_episode
from tdhd_rl.data.dataset import EpisodeDataset
from tdhd_rl.envs import SUITES, TASKS, Tracker, make_env, make_expert
from tdhd_rl.envs.hardware import (
    HardwareConfig,
    HardwareDualArmEnv,
    ObjectTracker,
    SimArms,
    SimDriver,
    SimObjectTracker,
    make_hardware_env,
    make_sim_hardware_env,
)
from tdhd_rl.envs.needle_scene import NeedleScene
from tdhd_rl.envs.tracking import TrackerModel
from tdhd_rl.transforms import ChunkExecutor
from tests.test_envs import hold_chunk

CONF = str(Path(__file__).resolve().parents[1] / "conf")
IMAGE_KEYS = {keys.IMAGE, keys.DEPTH}
NOT_TIMED = {"watchdog_timeout": 5.0}  # (as in test_hardware.py: a loaded machine cannot trip it)


def hold_action(td) -> torch.Tensor:
    tcp, jaw = td[keys.TCP_POSE], td[keys.INSTRUMENT]
    return torch.cat([tcp[0:6], jaw[0:2].mean().reshape(1), tcp[6:12], jaw[2:4].mean().reshape(1)])


def drive(env, steps, *, render=True, expert=None):
    """Reset and ``steps`` steps (the expert's action, or holding), ``render`` a bool or a list
    of flags; returns the observations (reset first) as a list of tensordicts."""
    td = env.reset()
    out = [td.clone()]
    for i in range(steps):
        flag = render[i] if isinstance(render, (list, tuple)) else render
        td = expert(td) if expert is not None else td.set(keys.ACTION, hold_action(td))
        td.set(keys.RENDER, torch.tensor(bool(flag)))
        td = env.step_mdp(env.step(td))
        out.append(td.clone())
    return out


# -- the tracker model alone ----------------------------------------------------------------------
def constant_model(config, truth=np.zeros((3, 3)), seed=0):
    return TrackerModel(config, measure=lambda: (truth, np.zeros(0)), report=lambda p, c: p.reshape(-1),
                        rng=np.random.default_rng(seed))


def test_noise_has_the_configured_sigma_and_no_bias():
    truth = np.array([[0.01, -0.02, 0.03], [0.0, 0.0, 0.02], [-0.01, 0.0, 0.025]])
    model = constant_model(Tracker(sigma=0.002), truth)
    model.reset()
    errors = np.stack([model.refresh()[0] - truth.reshape(-1) for _ in range(4000)])
    n = errors.size
    assert abs(errors.std() - 0.002) < 0.03 * 0.002
    assert abs(errors.mean()) < 4 * 0.002 / np.sqrt(n)
    assert np.abs(np.corrcoef(errors[:, 0], errors[:, 1])[0, 1]) < 0.1  # independent coordinates
    zero = constant_model(Tracker(sigma=0.0), truth)
    zero.reset()
    assert np.array_equal(zero.refresh()[0], truth.reshape(-1))


def test_dropout_holds_the_last_report_and_clears_valid():
    model = constant_model(Tracker(sigma=0.001, dropout=0.3))
    model.reset()
    first, valid = model.refresh()
    assert valid  # the first refresh of an episode always reports
    last, flags = first.copy(), []
    for _ in range(3000):
        value, valid = model.refresh()
        flags.append(valid)
        if valid:
            assert not np.array_equal(value, last)  # a fresh report (fresh noise)
        else:
            assert np.array_equal(value, last)  # held
        last = value.copy()
    assert abs((1 - np.mean(flags)) - 0.3) < 0.04


@pytest.mark.parametrize("latency", [0, 1, 3])
def test_latency_delays_the_report_by_exactly_n_steps(latency):
    step = [0]
    model = TrackerModel(Tracker(sigma=0.0, latency=latency), measure=lambda: (np.full((1, 3), float(step[0])), np.zeros(0)),
                         report=lambda p, c: p.reshape(-1))
    model.reset()
    assert model.refresh()[0][0] == 0.0
    for t in range(1, 10):
        step[0] = t
        model.record()
        assert model.refresh()[0][0] == max(0, t - latency)


@pytest.mark.parametrize("options, match", [
    (dict(sigma=-0.001), r"sigma must be a finite number >= 0 \[m\], got -0.001"),
    (dict(sigma=float("nan")), "sigma"),
    (dict(dropout=1.0), r"dropout must be a probability in \[0, 1\), got 1.0"),
    (dict(dropout=-0.1), "dropout"),
    (dict(latency=-1), "latency must be an integer >= 0 \\(control steps\\), got -1"),
    (dict(latency=1.5), "latency"),
    (dict(latency=True), "latency"),
])
def test_tracker_rejects_bad_settings(options, match):
    with pytest.raises(ValueError, match=match):
        Tracker(**options)
    with pytest.raises(ValueError, match=match):
        make_env("needle_reach", observation="state", tracker=options)


def test_bad_observation_modes_and_options_are_named():
    with pytest.raises(ValueError, match=r"observation.*unknown observation mode 'rgb'; choose one of \['image', 'state', 'image\+state'\]"):
        make_env("needle_reach", observation="rgb")
    with pytest.raises(ValueError, match="bad Tracker options .*'noise'"):
        make_env("needle_reach", observation="state", tracker={"noise": 0.001})
    with pytest.raises(ValueError, match="HardwareConfig.observation: unknown observation mode 'depth'"):
        HardwareConfig(observation="depth")
    with pytest.raises(ValueError, match="EpisodeDataset: unknown observation mode 'states'"):
        EpisodeDataset(["x.hdf5"], 8, observation="states")


# -- the suites' layouts ------------------------------------------------------------------------------
def test_each_suite_defines_its_tracked_layout():
    needle, tissue = SUITES["needle"], SUITES["tissue"]
    assert needle.tracked_layout == (("midpoint", 3), ("tip", 3), ("swage", 3)) and needle.tracked_dim == 9
    assert [n for n, _ in tissue.tracked_layout] == ["lesion_point", "lesion_axis", "cut_target", "connections_left"]
    assert tissue.tracked_dim == 10 and tissue.tracked_slices["connections_left"] == slice(9, 10)
    for name in ("needle_reach", "tissue_reach"):
        env = make_env(name, observation="state", privileged=True, tracker={"sigma": 0.0}, seed=0)
        td = env.reset()
        d = env.suite.tracked_dim
        assert env.observation_spec[keys.TRACKED].shape == (d,) and td[keys.TRACKED].shape == (d,)
        assert td[keys.TRACKED].dtype == torch.float32 and td[keys.TRACKED_VALID].dtype == torch.bool
        torch.testing.assert_close(td[keys.TRACKED], td[keys.PRIVILEGED, "tracked"])  # sigma 0: the truth
        sl = env.suite.tracked_slices
        priv = td[keys.PRIVILEGED]
        if "midpoint" in sl:
            torch.testing.assert_close(td[keys.TRACKED][sl["midpoint"]], priv["midpoint"])
        else:
            torch.testing.assert_close(td[keys.TRACKED][sl["lesion_point"]], priv["lesion_point"])
            torch.testing.assert_close(td[keys.TRACKED][sl["lesion_axis"]], priv["lesion_axis"], atol=1e-5, rtol=0)
            torch.testing.assert_close(td[keys.TRACKED][sl["cut_target"]], priv["cut_target"])
            assert td[keys.TRACKED][sl["connections_left"]].item() == priv["connections"].item() == 3
        env.close()


# -- the simulated env ---------------------------------------------------------------------------------
def test_env_noise_against_the_privileged_truth():
    env = make_env("needle_reach", observation="state", privileged=True, seed=0)  # default sigma 0.5 mm
    obs = drive(env, 150, expert=make_expert(env))
    err = torch.stack([o[keys.TRACKED] - o[keys.PRIVILEGED, "tracked"] for o in obs]).double()
    n = err.numel()
    assert abs(err.std().item() - 0.0005) < 0.08 * 0.0005
    assert abs(err.mean().item()) < 4 * 0.0005 / np.sqrt(n)
    env.close()
    # the tissue's measured positions: lesion point and cut target
    env = make_env("tissue_reach", observation="state", privileged=True, tracker={"sigma": 0.001}, seed=0)
    obs = drive(env, 40, expert=make_expert(env))
    sl = env.suite.tracked_slices
    err = torch.stack([torch.cat([(o[keys.TRACKED] - o[keys.PRIVILEGED, "tracked"])[sl[k]] for k in ("lesion_point", "cut_target")])
                       for o in obs]).double()
    assert abs(err.std().item() - 0.001) < 0.2 * 0.001
    axis = torch.stack([o[keys.TRACKED][sl["lesion_axis"]] for o in obs])
    torch.testing.assert_close(axis.norm(dim=-1), torch.ones(len(obs)))  # still a unit vector
    env.close()


def test_env_dropout_holds_and_clears_valid():
    env = make_env("needle_reach", observation="state", tracker={"dropout": 0.4}, seed=1)
    obs = drive(env, 120)
    valid = [bool(o[keys.TRACKED_VALID]) for o in obs]
    assert valid[0]  # the reset's refresh reports
    for prev, o in zip(obs, obs[1:]):
        same = torch.equal(o[keys.TRACKED], prev[keys.TRACKED])
        assert same == (not bool(o[keys.TRACKED_VALID]))
    assert 0.25 < 1 - np.mean(valid[1:]) < 0.55
    env.close()


def test_env_latency_delays_by_exactly_n_steps():
    # the pick lifts the needle, so the truth moves step by step
    n = 3
    env = make_env("needle_pick", observation="state", privileged=True, tracker={"sigma": 0.0, "latency": n}, seed=0)
    obs = drive(env, 40, expert=make_expert(env))
    tracked = [o[keys.TRACKED] for o in obs]
    truth = [o[keys.PRIVILEGED, "tracked"] for o in obs]
    assert not torch.equal(truth[-1], truth[-1 - n])  # it moved
    for t in range(len(obs)):
        assert torch.equal(tracked[t], truth[max(0, t - n)]), t
    env.close()


def test_tracker_refreshes_only_at_render_steps():
    env = make_env("needle_reach", observation="state", seed=0)
    flags = [False, False, True, False, True, True, False, False]
    obs = drive(env, len(flags), render=flags)
    for flag, prev, o in zip(flags, obs, obs[1:]):
        assert torch.equal(o[keys.TRACKED], prev[keys.TRACKED]) == (not flag)
    assert env.tracker_refreshes == 1 + sum(flags)  # the reset's and the flagged steps'
    env.close()
    # through the chunk executor: one refresh per chunk, at its last step
    env = TransformedEnv(make_env("needle_reach", observation="state", seed=0), ChunkExecutor(horizon=10))
    td = env.reset()
    before = env.base_env.tracker_refreshes
    td[keys.CHUNK], td[keys.EXEC_LEN] = hold_chunk(td, 10), torch.tensor(7)
    out = env.step(td)
    assert out["next", keys.EXEC_STEPS].item() == 7 and env.base_env.tracker_refreshes == before + 1
    env.close()


def test_state_mode_renders_no_camera():
    env = make_env("needle_reach", observation="state", seed=0)

    def no_camera(*args, **kwargs):
        raise AssertionError("a camera was rendered in state mode")

    env.scene.render = no_camera
    obs = drive(env, 5, render=True)
    assert env.render_count == 0
    spec_keys = set(env.observation_spec.keys(True))
    assert not spec_keys & IMAGE_KEYS and keys.TRACKED in spec_keys and keys.TRACKED_VALID in spec_keys
    assert not set(obs[-1].keys(True)) & IMAGE_KEYS
    env.close()
    both = make_env("needle_reach", observation="image+state", seed=0)
    drive(both, 3, render=True)
    assert both.render_count == 4 and {keys.IMAGE, keys.TRACKED} <= set(both.observation_spec.keys(True))
    both.close()


def test_the_simulation_is_the_same_in_every_mode():
    """The tracker draws from its own stream: same seed, same episode in every mode; the image
    mode's views are the image+state mode's."""
    runs = {}
    for mode in ("image", "state", "image+state"):
        env = make_env("needle_reach", observation=mode, privileged=True, seed=4)
        runs[mode] = drive(env, 25, expert=make_expert(env))
        env.close()
    for mode in ("state", "image+state"):
        for a, b in zip(runs["image"], runs[mode]):
            assert torch.equal(a[keys.STATE], b[keys.STATE])
    for a, b in zip(runs["image"], runs["image+state"]):
        assert torch.equal(a[keys.camera_key(keys.EXTERIOR)], b[keys.camera_key(keys.EXTERIOR)])
    for a, b in zip(runs["state"], runs["image+state"]):
        assert torch.equal(a[keys.TRACKED], b[keys.TRACKED])  # same seed, same tracker draws


def test_tracker_noise_is_seeded():
    def reports(seed):
        env = make_env("needle_reach", observation="state", tracker={"dropout": 0.2}, seed=seed)
        obs = drive(env, 10)
        env.close()
        return torch.stack([o[keys.TRACKED] for o in obs]), [bool(o[keys.TRACKED_VALID]) for o in obs]

    a, b, c = reports(7), reports(7), reports(8)
    assert torch.equal(a[0], b[0]) and a[1] == b[1]
    assert not torch.equal(a[0], c[0])


@pytest.mark.parametrize("mode", ["image", "state", "image+state"])
@pytest.mark.parametrize("name", ["needle_reach", "tissue_reach"])
def test_check_env_specs_every_mode(name, mode):
    env = make_env(name, observation=mode, image_size=(16, 16), seed=0)
    check_env_specs(env, seed=0)
    env.close()


@pytest.mark.parametrize("mode", ["state", "image+state"])
def test_check_env_specs_serial(mode):
    env = SerialEnv(2, [functools.partial(make_env, "needle_pick", observation=mode, privileged=True, image_size=(16, 16), seed=i)
                        for i in range(2)])
    check_env_specs(env, seed=0)
    env.close()


@pytest.mark.parametrize("mode", ["state", pytest.param("image+state", marks=pytest.mark.slow)])
def test_check_env_specs_parallel(mode):
    env = ParallelEnv(2, [functools.partial(make_env, "needle_reach", observation=mode, image_size=(16, 16), seed=i)
                          for i in range(2)])
    try:
        check_env_specs(env, seed=0)
    finally:
        env.close()


@pytest.mark.parametrize("name", sorted(n for n in TASKS))
def test_hydra_env_configs_have_the_modes(name):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        default = compose(overrides=[f"+env={name}"])
        cfg = compose(overrides=[f"+env={name}", "env.observation=state", "env.tracker.dropout=0.1", "env.seed=0"])
    assert default.env.observation == "image"
    assert dict(default.env.tracker) == {"sigma": Tracker().sigma, "dropout": Tracker().dropout, "latency": Tracker().latency}
    if name != "needle_reach":
        return  # (composing is the check; one env is built)
    env = instantiate(cfg.env, _convert_="all")
    assert env.observation == "state" and env.tracker.dropout == 0.1
    env.close()


# -- demonstrations and the dataset ---------------------------------------------------------------------
def small_cfg(out_dir, **overrides):
    cfg = dict(suite="needle", tasks=["needle_reach"], episodes_per_task=1, train_fraction=1.0, out_dir=str(out_dir),
               image_size=[16, 16], seed=0, max_attempts=3, workers=1)
    cfg.update(overrides)
    return cfg


def test_hdf5_round_trip_of_the_tracked_state(tmp_path):
    env = make_env("needle_reach", observation="image+state", privileged=True, image_size=(16, 16),
                   tracker={"dropout": 0.3}, seed=0)
    rollout = env.rollout(20, make_expert(env))
    env.close()
    path = write_episode(tmp_path / "episode_0.hdf5", episode_from_rollout(rollout, ("reach",)), attrs=dict(task="needle_reach"))
    with h5py.File(path) as f:
        assert f.attrs["observation"] == "image+state"
        assert f["observations/tracked"].shape == (20, 9) and f["observations/tracked"].dtype == np.float32
        assert f["observations/tracked_valid"].shape == (20,) and f["observations/tracked_valid"].dtype == bool
    td = read_episode(path)
    assert torch.equal(td[keys.TRACKED], rollout[keys.TRACKED])
    assert torch.equal(td[keys.TRACKED_VALID], rollout[keys.TRACKED_VALID])
    assert not bool(td[keys.TRACKED_VALID].all())  # the dropouts were stored
    assert torch.equal(td[keys.camera_key(keys.EXTERIOR)], rollout[keys.camera_key(keys.EXTERIOR)])
    assert keys.camera_key(keys.EXTERIOR) not in read_episode(path, images=False).keys(True)


def test_collections_store_the_tracked_state_and_a_state_only_one_renders_nothing(tmp_path):
    import tdhd_rl.collect as collect

    run(small_cfg(tmp_path / "image"))
    run(small_cfg(tmp_path / "state", observation="state"))
    state_envs = [env for key, env in collect._ENVS.items() if key[2] == "state"]
    assert state_envs and all(env.render_count == 0 for env in state_envs)
    image_file = tmp_path / "image" / "needle_reach" / "episode_0.hdf5"
    state_file = tmp_path / "state" / "needle_reach" / "episode_0.hdf5"
    with h5py.File(image_file) as f:
        assert f.attrs["observation"] == "image+state" and "images" in f["observations"]
        assert "tracked" in f["observations"]
    with h5py.File(state_file) as f:
        assert f.attrs["observation"] == "state"
        assert "images" not in f["observations"] and "depth" not in f["observations"]
        assert json.loads(f.attrs["tracked_layout"]) == [["midpoint", 3], ["tip", 3], ["swage", 3]]
        assert f.attrs["tracker_sigma"] == 0.0005 and f.attrs["tracker_latency"] == 0
    a, b = read_episode(image_file), read_episode(state_file)
    assert torch.equal(a[keys.ACTION], b[keys.ACTION])  # the same episode in either mode
    assert torch.equal(a[keys.TRACKED], b[keys.TRACKED])

    # the dataset: what each mode needs, from either collection
    data = EpisodeDataset([state_file], 8, observation="state")
    sample = data.sample(4, generator=torch.Generator().manual_seed(0))
    assert sample[keys.TRACKED].shape == (4, 9) and sample[keys.TRACKED_VALID].shape == (4, 1)
    assert keys.camera_key(keys.EXTERIOR) not in sample.keys(True)
    assert data.tracked_dim == 9 and data.tracked_layout == (("midpoint", 3), ("tip", 3), ("swage", 3))
    assert data.tracked_states().shape[1] == 9
    both = EpisodeDataset([image_file], 8, observation="image+state").sample(2)
    assert keys.camera_key(keys.EXTERIOR) in both.keys(True) and keys.TRACKED in both.keys(True)
    image = EpisodeDataset([image_file], 8)  # the default mode carries the tracked state too
    assert image.observation == "image" and image.tracked_dim == 9
    for mode in ("image", "image+state"):
        with pytest.raises(ValueError, match=rf"{state_file}: observation='{mode.replace('+', '[+]')}' needs the camera views.*"
                                             r"\('observation', 'image', 'exterior'\)"):
            EpisodeDataset([state_file], 8, observation=mode)


def test_dataset_names_an_episode_without_the_tracked_state(tmp_path):
    env = make_env("needle_reach", privileged=True, image_size=(16, 16), seed=0)  # image mode: no tracked state
    rollout = env.rollout(10, make_expert(env))
    env.close()
    path = write_episode(tmp_path / "episode_0.hdf5", episode_from_rollout(rollout, ("reach",)), attrs=dict(task="needle_reach"))
    assert read_episode(path).get_non_tensor("meta")["observation"] == "image"
    with pytest.raises(ValueError, match=rf"{path}: observation='state' needs the tracked object state \('observation', 'tracked'\)"):
        EpisodeDataset([path], 8, observation="state")
    data = EpisodeDataset([path], 8)
    assert data.tracked_dim is None and keys.TRACKED not in data.sample(2).keys(True)


def test_collect_rejects_a_bad_mode_or_tracker(tmp_path):
    with pytest.raises(ValueError, match="collect.observation: unknown observation mode 'pixels'"):
        run(small_cfg(tmp_path, observation="pixels"))
    with pytest.raises(ValueError, match=r"collect.tracker: Tracker: dropout must be a probability in \[0, 1\), got 1.5"):
        run(small_cfg(tmp_path, tracker=dict(dropout=1.5)))
    assert not (tmp_path / "needle_reach").exists()


# -- the hardware env ---------------------------------------------------------------------------------
@pytest.mark.parametrize("task", ["needle_reach", "tissue_reach"])
def test_hardware_state_mode_specs_and_no_camera(task):
    env = make_sim_hardware_env(task, observation="state", config={"max_steps": 6, **NOT_TIMED})
    assert env.cameras == {}

    def no_camera(*args, **kwargs):
        raise AssertionError("a camera was rendered in state mode")

    env.driver.sim.scene.render = no_camera
    check_env_specs(env)
    td = env.rollout(4)
    assert td["next", keys.TRACKED].shape == (4, SUITES[TASKS[task].suite].tracked_dim)
    assert not set(td["next"].keys(True)) & IMAGE_KEYS
    assert ("hardware", "camera_skew") not in env.observation_spec.keys(True)
    env.close()


@pytest.mark.parametrize("mode", ["state", "image+state"])
def test_hardware_specs_equal_the_simulated_envs(mode):
    hw = make_sim_hardware_env("needle", observation=mode, config={"diagnostics": False})
    sim = make_env("needle", observation=mode)
    assert hw.observation_spec == sim.observation_spec
    hw.close()
    sim.close()


def test_hardware_state_mode_serial_specs():
    env = SerialEnv(2, [lambda s=s: make_sim_hardware_env("needle_reach", observation="state", seed=s,
                                                          config={"max_steps": 4, **NOT_TIMED}) for s in (0, 1)])
    check_env_specs(env)
    env.close()


class ScriptedTracker(ObjectTracker):
    """A stand-in for a real tracker: reports 0, 1, 2, ... with a validity pattern."""

    layout = SUITES["needle"].tracked_layout

    def __init__(self, valid=(True,), dim=9):
        self.reads, self.resets, self.valid, self.d = 0, 0, list(valid), dim

    def reset(self):
        self.resets += 1

    def read(self):
        self.reads += 1
        valid = self.valid[(self.reads - 1) % len(self.valid)]
        return np.full(self.d, float(self.reads) if valid else np.nan), valid


def test_a_real_tracker_plugs_in():
    tracker = ScriptedTracker(valid=(True, False, True))
    sim = SimArms(NeedleScene())
    env = HardwareDualArmEnv(SimDriver(sim), {}, tracker=tracker, watchdog_thread=False,
                             config={"task": "needle_reach", "observation": "state", "pace": False})
    check = env.reset()
    assert tracker.resets == 1 and check[keys.TRACKED][0].item() == 1.0
    td, seen = check, []
    for flag in (False, True, True, False, True):
        td = env.step_mdp(env.step(td.set(keys.ACTION, hold_action(td)).set(keys.RENDER, torch.tensor(flag))))
        seen.append((td[keys.TRACKED][0].item(), bool(td[keys.TRACKED_VALID])))
    # read at the rendered steps only; an invalid (NaN) report holds the last valid one
    assert tracker.reads == 4
    assert seen == [(1.0, True), (1.0, False), (3.0, True), (3.0, True), (4.0, True)]
    env.close()
    with pytest.raises(ValueError, match="needs an ObjectTracker"):
        HardwareDualArmEnv(SimDriver(SimArms(NeedleScene())), {}, config={"task": "needle_reach", "observation": "state"})
    bad = HardwareDualArmEnv(SimDriver(SimArms(NeedleScene())), {}, tracker=ScriptedTracker(dim=7), watchdog_thread=False,
                             config={"task": "needle_reach", "observation": "state", "pace": False})
    with pytest.raises(ValueError, match=r"reported shape \(7,\); task 'needle_reach' needs \(9,\)"):
        bad.reset()
    bad.close()


def test_sim_object_tracker_records_per_control_period():
    class Counting:
        """A suite stand-in whose measurement is the simulation's step count."""

        tracked_layout = (("steps", 3),)

        def __init__(self, sim):
            self.sim = sim

        def tracked_measure(self, scene):
            return np.full((1, 3), float(self.sim.steps)), np.zeros(0)

        def tracked_state(self, points, counts):
            return points.reshape(-1)

    sim = SimArms(NeedleScene())
    tracker = SimObjectTracker(sim, Counting(sim), {"sigma": 0.0, "latency": 2})
    tracker.reset()
    start = sim.steps
    for _ in range(5):
        sim.step()
    value, valid = tracker.read()
    assert valid and value[0] == start + 3  # the step count two control periods ago
    tracker.close()
    assert tracker.model.record not in sim.on_step


def test_hardware_realman_state_mode_needs_a_tracker():
    with pytest.raises(ValueError, match="set env.object_tracker"):
        make_hardware_env("realman", "needle_reach", observation="state",
                          addresses={"left": ["127.0.0.1", 1], "right": ["127.0.0.1", 2]})


def test_hardware_hydra_config_state_mode():
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose(overrides=["+env=hardware", "env.backend=sim", "env.name=needle_reach", "env.observation=state",
                                 "env.tracker.sigma=0.001", "env.hardware.watchdog_timeout=5.0"])
    env = instantiate(cfg.env, _convert_="all")
    assert env.hw.observation == "state" and env.tracker.config.sigma == 0.001
    assert keys.TRACKED in env.reset().keys(True)
    env.close()


def test_hardware_recorded_state_episode(tmp_path):
    import os

    from tdhd_rl.envs.hardware.record import KeyboardTeleop, record_episode

    env = make_sim_hardware_env("needle_reach", observation="state", config={"max_steps": 6, **NOT_TIMED})
    r, w = os.pipe()
    os.write(w, b"dd")
    path = record_episode(env, KeyboardTeleop(r, step=0.002), tmp_path / "episode_0.hdf5")
    env.close()
    with h5py.File(path) as f:
        assert f.attrs["observation"] == "state" and "images" not in f["observations"]
        assert f["observations/tracked"].shape == (6, 9) and json.loads(f.attrs["tracked_layout"])[0] == ["midpoint", 3]
    assert EpisodeDataset([path], 4, observation="state").tracked_dim == 9
