"""The hardware env stack without hardware: safety filter, watchdog, e-stop, stale state,
faults, cameras, pacing, recording, specs (docs/hardware.md)."""
from __future__ import annotations

import os
import time

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torchrl.envs import SerialEnv
from torchrl.envs.utils import check_env_specs

from tdhd_rl import keys
from tdhd_rl.envs import make_env
from tdhd_rl.envs.hardware import (
    CLAMP_FLAGS,
    DeadlinePacer,
    DriverTimeout,
    EStopEngaged,
    FakeCamera,
    FaultInjectingDriver,
    HardwareDualArmEnv,
    NonFiniteCommand,
    SafetyFilter,
    SafetyLimits,
    SimArms,
    SimDriver,
    StaleFrameError,
    StaleStateError,
    Watchdog,
    make_sim_cameras,
    make_sim_hardware_env,
)
from tdhd_rl.envs.hardware.kinematics import ArmKinematics
from tdhd_rl.envs.needle_scene import NeedleScene
from tdhd_rl.envs.platform import JAW_LIMIT


class Clock:
    """An injected monotonic clock: ``sleep`` advances it."""

    def __init__(self, t: float = 100.0):
        self.t = t

    def __call__(self) -> float:
        return self.t

    def advance(self, dt: float) -> None:
        self.t += dt


@pytest.fixture(scope="module")
def kin():
    k = ArmKinematics()
    yield k
    k.close()


@pytest.fixture(scope="module")
def home(kin):
    return np.stack([kin.home("left"), kin.home("right")])


def make_env_with_clock(task="needle_reach", **config):
    clock = Clock()
    sim = SimArms(NeedleScene(), clock=clock)
    env = HardwareDualArmEnv(SimDriver(sim), make_sim_cameras(sim), config={"task": task, "pace": False, **config},
                             clock=clock, sleep=clock.advance, watchdog_thread=False)
    return env, clock, sim


def hold_action(td) -> torch.Tensor:
    """The 14-D action that keeps both TCPs where they are."""
    obs = td[keys.OBSERVATION]
    tcp, jaw = obs["tcp_pose"], obs["instrument"]
    return torch.cat([tcp[0:6], jaw[0:2].mean().reshape(1), tcp[6:12], jaw[2:4].mean().reshape(1)])


# -- specs --------------------------------------------------------------------------------------
#: tests that are not about timing run the real-time watchdog with a timeout a loaded machine
#: cannot trip (a rendered step of a SerialEnv pair can take longer than two control periods)
NOT_TIMED = {"watchdog_timeout": 5.0}


@pytest.mark.parametrize("task", ["needle_reach", "tissue_reach"])
def test_check_env_specs(task):
    env = make_sim_hardware_env(task, config={"max_steps": 6, **NOT_TIMED})
    check_env_specs(env)
    env.close()


def test_check_env_specs_serial():
    env = SerialEnv(2, [lambda s=s: make_sim_hardware_env("needle_reach", config={"max_steps": 4, **NOT_TIMED}, seed=s) for s in (0, 1)])
    check_env_specs(env)
    env.close()


def test_specs_equal_the_simulated_env_without_diagnostics():
    hw = make_sim_hardware_env("needle", config={"diagnostics": False})
    sim = make_env("needle")
    assert hw.observation_spec == sim.observation_spec
    assert hw.action_spec == sim.action_spec
    assert hw.full_done_spec == sim.full_done_spec and hw.reward_spec == sim.reward_spec
    hw.close()
    sim.close()


def test_no_second_tokenization_beside_the_instruction():
    """As the simulated env: the instruction goes out as text only (the policy tokenizes it
    with its checkpoint's vocabulary), not as word ids from a vocabulary of its own."""
    hw = make_sim_hardware_env("needle_reach", config=NOT_TIMED)
    td = hw.reset()
    assert td[keys.INSTRUCTION] == "move the left instrument to the needle midpoint"
    assert (keys.OBSERVATION, "instruction_tokens") not in td.keys(True)
    assert (keys.OBSERVATION, "instruction_tokens") not in hw.observation_spec.keys(True)
    hw.close()


def test_diagnostics_are_extra_keys_only():
    hw = make_sim_hardware_env("needle")
    sim = make_env("needle")
    extra = set(hw.observation_spec.keys(True, True)) - set(sim.observation_spec.keys(True, True))
    assert extra and all(k[0] == "hardware" for k in extra)
    for k in sim.observation_spec.keys(True, True):
        assert hw.observation_spec[k] == sim.observation_spec[k]
    hw.close()
    sim.close()


def test_fk_matches_pybullet(kin):
    """The filter's vectorized forward kinematics against the simulated scene's own."""
    from tdhd_rl.envs.geometry import quat_to_matrix

    rng = np.random.default_rng(0)
    scene = NeedleScene()
    for side in ("left", "right"):
        arm = scene.arms[side]
        for _ in range(5):
            q = np.array(arm["home"]) + rng.normal(0, 0.3, 6)
            for j, v in zip(arm["arm_joints"], q):
                scene.client.resetJointState(arm["body"], j, v)
            pos, quat = scene.tcp_pose(side)
            fk_pos, fk_rot = kin.fk(side, q)
            np.testing.assert_allclose(fk_pos, pos, atol=1e-7)
            np.testing.assert_allclose(fk_rot, quat_to_matrix(quat), atol=1e-6)
    scene.close()


# -- the safety filter ---------------------------------------------------------------------------
finite = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False)
anything = st.one_of(finite, st.just(float("nan")), st.just(float("inf")), st.just(-float("inf")), st.floats(-1e12, 1e12))


def check_invariants(f: SafetyFilter, q_cmd, jaw_cmd, q_meas, v_prev, jaw_prev, res) -> None:
    dt = f.dt
    lo, hi = np.minimum(f.lower, q_meas), np.maximum(f.upper, q_meas)
    assert np.isfinite(res.joints).all() and np.isfinite(res.instrument).all()
    assert (res.joints >= lo - 1e-12).all() and (res.joints <= hi + 1e-12).all(), "joint limits"
    step = res.joints - q_meas
    assert (np.abs(step) <= f.vmax * dt + 1e-9).all(), "velocity"
    v = step / dt
    exempt = res.flags["workspace"] | res.flags["joint_limit"]
    accel_ok = (np.abs(v - v_prev) <= f.amax * dt + 1e-6).all(-1)
    assert (accel_ok | exempt).all(), "acceleration"
    tcp_meas = np.stack([f.kin.fk(s, q_meas[i])[0] for i, s in enumerate(("left", "right"))])
    tcp = np.stack([f.kin.fk(s, res.joints[i])[0] for i, s in enumerate(("left", "right"))])
    inside = ((tcp_meas >= f.box_low) & (tcp_meas <= f.box_high)).all(-1)
    ok_box = ((tcp >= f.box_low - 1e-9) & (tcp <= f.box_high + 1e-9)).all(-1)
    assert (ok_box | ~inside).all(), "workspace"
    assert (res.instrument >= f.limits.instrument_low).all() and (res.instrument <= f.limits.instrument_high).all()
    if jaw_prev is not None:
        assert (np.abs(res.instrument - jaw_prev) <= f.limits.max_instrument_speed * dt + 1e-9).all()
    # every clamp is flagged: an arm without flags gets exactly what it asked for
    for i in range(2):
        if not any(res.flags[k][i] for k in CLAMP_FLAGS):
            np.testing.assert_array_equal(res.joints[i], q_cmd[i])
            np.testing.assert_array_equal(res.instrument[i], jaw_cmd[i])


@settings(max_examples=300, deadline=None)
@given(
    q=st.lists(anything, min_size=12, max_size=12),
    jaw=st.lists(anything, min_size=4, max_size=4),
    offset=st.lists(st.floats(-0.3, 0.3), min_size=12, max_size=12),
    scale=st.sampled_from([1e-4, 1e-2, 1.0, 1e3]),
)
def test_filter_property(kin, home, q, jaw, offset, scale):
    f = SafetyFilter(SafetyLimits(), kin)
    q_meas = home + np.array(offset).reshape(2, 6) * 0.3
    q_cmd = q_meas + np.array(q).reshape(2, 6) * scale
    jaw_cmd = np.array(jaw).reshape(2, 2)
    if not (np.isfinite(q_cmd).all() and np.isfinite(jaw_cmd).all()):
        with pytest.raises(NonFiniteCommand):
            f.filter(q_cmd, jaw_cmd, q_meas)
        return
    res = f.filter(q_cmd, jaw_cmd, q_meas)
    check_invariants(f, q_cmd, jaw_cmd, q_meas, np.zeros((2, 6)), None, res)


def test_filter_passes_small_commands_untouched(kin, home):
    f = SafetyFilter(SafetyLimits(), kin)
    q_cmd = home + 0.001
    res = f.filter(q_cmd, np.full((2, 2), 0.3), home)
    assert not any(res.any(k) for k in CLAMP_FLAGS)
    np.testing.assert_array_equal(res.joints, q_cmd)


def test_filter_rejects_bad_limits():
    with pytest.raises(ValueError, match="max_joint_velocity"):
        SafetyLimits(max_joint_velocity=0.0)
    with pytest.raises(ValueError, match="workspace box"):
        SafetyLimits(workspace_low=(0.1, 0, 0), workspace_high=(0.0, 1, 1))
    with pytest.raises(ValueError, match="instrument range"):
        SafetyLimits(instrument_high=JAW_LIMIT + 1)


def test_workspace_soft_margin_never_crosses(kin, home):
    """Pushing one TCP outward forever: it approaches the face and never crosses it."""
    limits = SafetyLimits(workspace_high=(0.12, 0.12, 0.12), soft_margin=0.01)
    f = SafetyFilter(limits, kin)
    q = home.copy()
    z = []
    for _ in range(200):
        pos, quat = kin.tcp_pose("left", q[0])
        goal = kin.ik("left", q[0], pos + [0, 0, 0.01], quat)
        res = f.filter(np.stack([goal, q[1]]), np.full((2, 2), 0.3), q)
        q = res.joints
        z.append(res.tcp[0, 2])
    assert max(z) <= 0.12
    assert max(z) > 0.11  # it did get into the margin band


def run_against_sim(n: int, seed: int, kin) -> dict:
    """``n`` random / NaN / inf / huge commands through the filter against the sim driver."""
    rng = np.random.default_rng(seed)
    driver = SimDriver()
    driver.connect()
    f = SafetyFilter(SafetyLimits(), kin)
    counts = {"rejected": 0, "sent": 0, **{k: 0 for k in CLAMP_FLAGS}}
    state = driver.read_state()
    f.reset(instrument=state.instrument())
    v_prev, jaw_prev = np.zeros((2, 6)), state.instrument()
    for i in range(n):
        kind = rng.integers(6)
        q_meas = state.joints()
        q_cmd = q_meas + rng.normal(0, [1e-3, 0.05, 0.5, 5.0, 1e6, 0.02][kind], (2, 6))
        jaw_cmd = rng.uniform(-1, 2, (2, 2))
        if kind == 5:
            q_cmd.flat[rng.integers(12)] = rng.choice([np.nan, np.inf, -np.inf])
        if not np.isfinite(q_cmd).all():
            with pytest.raises(NonFiniteCommand):
                f.filter(q_cmd, jaw_cmd, q_meas)
            counts["rejected"] += 1
            continue
        res = f.filter(q_cmd, jaw_cmd, q_meas, state.instrument())
        check_invariants(f, q_cmd, jaw_cmd, q_meas, v_prev, jaw_prev, res)
        v_prev, jaw_prev = (res.joints - q_meas) / f.dt, res.instrument
        for k in CLAMP_FLAGS:
            counts[k] += int(res.any(k))
        driver.send_targets(res.joints, res.instrument)
        counts["sent"] += 1
        state = driver.read_state()
    driver.disconnect()
    return counts


def test_random_commands_against_sim_driver(kin):
    counts = run_against_sim(1500, 0, kin)
    assert counts["rejected"] > 100 and counts["sent"] > 1000
    assert all(counts[k] > 0 for k in ("velocity", "acceleration", "instrument", "joint_limit"))


@pytest.mark.slow
def test_1e5_random_commands_against_sim_driver(kin):
    counts = run_against_sim(100_000, 1, kin)
    assert counts["rejected"] + counts["sent"] == 100_000
    assert all(counts[k] > 0 for k in CLAMP_FLAGS)


# -- watchdog, e-stop, stale state, faults ---------------------------------------------------------
def test_watchdog_with_injected_clock():
    clock, trips = Clock(), []
    w = Watchdog(0.066, trips.append, clock=clock)
    assert not w.poll()  # not armed
    w.arm()
    clock.advance(0.05)
    assert not w.poll()
    w.feed()
    clock.advance(0.06)
    assert not w.poll()
    clock.advance(0.01)
    assert w.poll() and len(trips) == 1 and "no command" in trips[0]
    clock.advance(1.0)
    assert not w.poll() and w.trips == 1  # latched, fires once


def test_watchdog_trip_stops_and_latches_the_estop():
    env, clock, _sim = make_env_with_clock()
    td = env.reset()
    stops = env.driver.stops
    clock.advance(0.1)  # > two control periods without a command
    env.watchdog.poll()
    assert env.estop.engaged and env.driver.stops > stops
    with pytest.raises(EStopEngaged, match="watchdog"):
        env.step(td.set(keys.ACTION, hold_action(td)))
    with pytest.raises(EStopEngaged):
        env.reset()  # a new episode does not clear it
    env.reset_estop()
    td = env.reset()
    env.step(td.set(keys.ACTION, hold_action(td)))
    env.close()


def test_watchdog_quiet_while_commands_flow():
    env, clock, _sim = make_env_with_clock(max_steps=20)
    td = env.reset()
    for _ in range(20):
        td = env.step(td.set(keys.ACTION, hold_action(td)))["next"]
        clock.advance(1 / 30)
        env.watchdog.poll()
    assert not env.estop.engaged and env.watchdog.trips == 0
    env.close()


def test_emergency_stop_latches():
    env, _clock, _sim = make_env_with_clock()
    td = env.reset()
    env.emergency_stop("operator pressed the pedal")
    with pytest.raises(EStopEngaged, match="pedal"):
        env.step(td.set(keys.ACTION, hold_action(td)))
    env.reset_estop()
    env.reset()
    env.close()


def test_stale_state_raises_stops_and_ends_episode():
    env, clock, _sim = make_env_with_clock()
    td = env.reset()
    env.driver = FaultInjectingDriver(env.driver, stale_rate=1.0)
    env.driver.read_state()  # the reading that will be repeated
    clock.advance(0.5)
    stops = env.driver.inner.stops
    with pytest.raises(StaleStateError, match="old"):
        env.step(td.set(keys.ACTION, hold_action(td)))
    assert env.driver.inner.stops > stops
    with pytest.raises(RuntimeError, match="call reset"):
        env.step(td.set(keys.ACTION, hold_action(td)))
    env.close()


def test_non_finite_action_is_rejected_and_nothing_is_sent():
    env, _clock, _sim = make_env_with_clock()
    td = env.reset()
    sent = env.driver.commands_sent
    action = hold_action(td)
    action[3] = float("nan")
    with pytest.raises(NonFiniteCommand):
        env.step(td.set(keys.ACTION, action))
    assert env.driver.commands_sent == sent
    env.close()


def test_recovers_from_dropped_replies_and_lost_connections():
    # the watchdog runs on the wall clock; in this unpaced lockstep simulation a reconnect plus a
    # step took 79 ms on a loaded 2-core machine (> two 33 ms periods) and tripped it. The
    # watchdog has its own tests on an injected clock; this one is about retries and reconnects.
    env = make_sim_hardware_env("needle_reach", config={"max_steps": 40, "read_retries": 5, "reconnects": 3,
                                                        "watchdog_timeout": 2.0},
                                faults={"drop_rate": 0.2, "disconnect_rate": 0.03, "seed": 3})
    rollout = env.rollout(40, break_when_any_done=True)
    assert rollout.shape[0] == 40
    assert env.retries > 0 and env.reconnect_count > 0
    assert env.driver.injected["drop"] > 0 and env.driver.injected["disconnect"] > 0
    env.close()


def test_persistent_timeouts_stop_the_arms():
    env = make_sim_hardware_env("needle_reach", config={"read_retries": 2})
    td = env.reset()
    env.driver = FaultInjectingDriver(env.driver, drop_rate=1.0)
    with pytest.raises(DriverTimeout):
        env.step(td.set(keys.ACTION, hold_action(td)))
    assert env.driver.inner.stops >= 1
    env.close()


def test_fault_options_are_validated():
    with pytest.raises(ValueError, match="drop_rate"):
        FaultInjectingDriver(SimDriver(), drop_rate=2.0)
    with pytest.raises(ValueError, match="unknown SDK error codes"):
        FaultInjectingDriver(SimDriver(), error_codes=(7,))


# -- cameras and pacing -----------------------------------------------------------------------------
def cameras_with(exterior_mode: str, clock, lag=0.0):
    return {
        keys.EXTERIOR: FakeCamera(mode=exterior_mode, lag=lag, depth=True, clock=clock),
        keys.LEFT_WRIST: FakeCamera(clock=clock),
        keys.RIGHT_WRIST: FakeCamera(clock=clock),
    }


def test_frozen_camera_ends_the_episode():
    clock = Clock()
    sim = SimArms(NeedleScene(), clock=clock)
    env = HardwareDualArmEnv(SimDriver(sim), cameras_with("frozen", clock), config={"task": "needle_reach", "pace": False},
                             clock=clock, sleep=clock.advance, watchdog_thread=False)
    td = env.reset()
    clock.advance(0.5)
    with pytest.raises(StaleFrameError, match="exterior"):
        env.step(td.set(keys.ACTION, hold_action(td)))
    env.close()


def test_lagging_camera_within_age_and_skew_recorded():
    clock = Clock()
    sim = SimArms(NeedleScene(), clock=clock)
    env = HardwareDualArmEnv(SimDriver(sim), cameras_with("lagging", clock, lag=0.05), config={"task": "needle_reach", "pace": False},
                             clock=clock, sleep=clock.advance, watchdog_thread=False)
    td = env.reset()
    out = env.step(td.set(keys.ACTION, hold_action(td)))["next"]
    assert out["hardware", "camera_skew"].item() == pytest.approx(0.05, abs=1e-6)
    assert out["hardware", "frame_age"][0].item() == pytest.approx(0.05, abs=1e-6)
    env.close()


def test_camera_checks():
    clock = Clock()
    sim = SimArms(NeedleScene(), clock=clock)
    with pytest.raises(ValueError, match="missing"):
        HardwareDualArmEnv(SimDriver(sim), {keys.EXTERIOR: FakeCamera(depth=True)}, watchdog_thread=False)
    bad = cameras_with("live", clock)
    bad[keys.EXTERIOR] = FakeCamera(clock=clock)
    with pytest.raises(ValueError, match="RGB-D"):
        HardwareDualArmEnv(SimDriver(sim), bad, watchdog_thread=False)


def test_pacer_counts_overruns():
    clock = Clock(0.0)
    pacer = DeadlinePacer(30.0, clock=clock, sleep=clock.advance)
    pacer.wait()
    for _ in range(5):
        pacer.wait()  # sleeps to each deadline
    assert clock.t == pytest.approx(5 / 30) and pacer.overruns == 0
    clock.advance(0.1)  # a slow cycle
    assert pacer.wait() > 0.05 and pacer.overruns == 1
    t = clock.t
    pacer.wait()
    assert clock.t == pytest.approx(t + 1 / 30)  # restarted from now, no burst


def test_paced_loop_runs_at_control_rate():
    env, clock, _sim = make_env_with_clock(max_steps=30, pace=True)
    td = env.reset()
    t0 = clock.t
    for _ in range(30):
        td = env.step(td.set(keys.ACTION, hold_action(td)))["next"]
    assert clock.t - t0 == pytest.approx(29 / 30)  # the first cycle starts the schedule
    assert td["hardware", "overruns"].item() == 0
    env.close()


# -- behaviour, recording, context manager ------------------------------------------------------------
def test_tcp_command_tracks_like_the_simulator():
    """A TCP target 2 cm away: the hardware env moves there at the simulator's TCP speed limit."""
    env = make_sim_hardware_env("needle_reach", config={"max_steps": 60, **NOT_TIMED})
    td = env.reset()
    start = td["observation", "tcp_pose"][0:3].clone()
    action = hold_action(td)
    action[0:3] = start + torch.tensor([0.02, 0.0, 0.0])
    for _ in range(40):
        td = env.step(td.set(keys.ACTION, action))["next"]
    moved = td["observation", "tcp_pose"][0:3] - start
    assert moved[0].item() == pytest.approx(0.02, abs=2e-3)
    env.close()


def test_record_episode_round_trip(tmp_path):
    from tdhd_rl.data.hdf5 import read_episode
    from tdhd_rl.envs.hardware.record import KeyboardTeleop, record_episode

    env = make_sim_hardware_env("needle_reach", config={"max_steps": 25, **NOT_TIMED})
    r, w = os.pipe()
    os.write(w, b"dddddd")
    path = record_episode(env, KeyboardTeleop(r, step=0.002), tmp_path / "episode_0.hdf5")
    td = read_episode(path)
    assert td.shape[0] == 25 and not td["meta"]["sim"]
    assert td[keys.ACTION][-1, 0] - td[keys.ACTION][0, 0] == pytest.approx(0.0)  # all keys read on step 0
    import h5py

    with h5py.File(path) as f:
        assert f["hardware/applied_joints"].shape == (25, 12)
        assert set(f["hardware/clamp"]) >= set(CLAMP_FLAGS)
        assert np.all(np.diff(f["timestamps"][()]) > 0)
    env.close()


def test_context_manager_stops_and_disconnects():
    with make_sim_hardware_env("needle_reach") as env:
        td = env.reset()
        env.step(td.set(keys.ACTION, hold_action(td)))
        driver = env.driver
        stops = driver.stops
    assert not driver.connected and driver.stops == stops + 1


def test_an_episode_cut_short_by_the_recorder_does_not_trip_the_watchdog(tmp_path):
    """record_episode(max_steps=k) below the env's own limit ends the episode cleanly: the time
    spent writing the file (or an operator's pause) before the next reset is not a lost link."""
    from tdhd_rl.envs.hardware.record import KeyboardTeleop, record_episode

    env = make_sim_hardware_env("needle_reach", config={"watchdog_timeout": 0.05})
    r, w = os.pipe()
    os.write(w, b"dddd")
    record_episode(env, KeyboardTeleop(r, step=0.002), tmp_path / "episode_0.hdf5", max_steps=3)
    time.sleep(0.2)  # four watchdog periods without a command
    assert env.estop.reason is None
    env.reset()  # the next episode starts (an engaged e-stop would raise here)
    env.close()
