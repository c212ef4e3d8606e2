"""The scripts under scripts/ run in-process (their ``main(argv)``) and write what they say."""
import importlib.util
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from tests.test_policy import TOKENIZER

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"


def load_script(name: str):
    spec = importlib.util.spec_from_file_location(f"_script_{name}", SCRIPTS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_render_episode_writes_grid_and_gif(tmp_path, capsys):
    script = load_script("render_episode")
    h, w, n = 32, 48, 3
    png, gif = tmp_path / "episode.png", tmp_path / "episode.gif"
    summary = script.main([
        "--task", "needle_reach", "--seed", "0", "--image-size", str(h), str(w),
        "--frames", str(n), "--out", str(png), "--gif", str(gif),
    ])
    out = capsys.readouterr().out
    assert str(png) in out and str(gif) in out

    expected = (
        script.ROW_LABEL_W + n * w + (n + 1) * script.GAP,
        script.LABEL_H + 3 * h + 4 * script.GAP,
    )
    assert script.grid_size(n, h, w) == expected
    with Image.open(png) as im:
        assert im.size == expected
    assert summary["keyframes"][0] == 0 and summary["keyframes"][-1] == summary["outcome"]["steps"]
    assert len(summary["keyframes"]) == n

    with Image.open(gif) as im:
        assert im.n_frames > 1
        assert im.size == (3 * w + 2 * script.GAP, h)
    # atomic writes leave no temporary files behind
    assert sorted(p.name for p in tmp_path.iterdir()) == ["episode.gif", "episode.png"]


def test_keyframes_include_first_and_last():
    script = load_script("render_episode")
    idx = script.keyframe_indices(10, 3)
    assert len(idx) == 3 and idx[0] == 0 and idx[-1] == 9 and idx == sorted(set(idx))
    assert script.keyframe_indices(177, 6)[0] == 0 and script.keyframe_indices(177, 6)[-1] == 176
    assert script.keyframe_indices(2, 6) == [0, 1]


def test_open_loop_error_measures_a_checkpoint(tmp_path, capsys, tiny_policy_config):
    from tdhd_rl.collect import run as collect
    from tdhd_rl.modules import make_policy, save_policy

    collect(dict(suite="needle", tasks=["needle_reach"], episodes_per_task=1, train_fraction=1.0, out_dir=str(tmp_path / "data"),
                 image_size=[16, 16], seed=0, max_attempts=3, workers=1))
    tiny = tiny_policy_config(tokens_per_view=16, delta_action_dims=(0, 1, 2), delta_state_dims=(12, 13, 14))
    ckpt = save_policy(make_policy(tiny, tokenizer=TOKENIZER, seed=0), tmp_path / "p.pt")
    script = load_script("open_loop_error")
    summary = script.main(["--checkpoint", str(ckpt), "--data-dir", str(tmp_path / "data"), "--split", "train",
                           "--episodes", "1", "--every", "3", "--samples", "1", "--threads", "1"])
    out = capsys.readouterr().out
    assert "chunk step k= 0" in out and "end point of the chunk" in out
    assert summary["endpoint_xy_median_mm"]["end"] > 0  # the last frames' chunks cover the last step
    assert summary["episodes"] == 1 and summary["per_k_median_mm"][0] > 0
    # one sample per frame has no spread around its own mean
    assert all(d["spread"] == 0.0 for d in summary["k0_by_phase_median_mm"].values())
    # the signed bias: one median per axis and phase
    for phase, vec in summary["k0_signed_bias_median_mm"].items():
        assert len(vec) == 3 and "policy - expert (x, y, z)" in out
        assert np.linalg.norm(vec) > 0
    # the jaw's switches per chunk: the policy's (an untrained one flickers) and the expert's over the same steps
    assert set(summary["jaw_switches_per_chunk"]) == {"policy", "expert"} and "jaw switches" in out
    assert script.jaw_switches(np.array([[0.0, 0.55, 0.55, 0.0, 0.0], [0.55, 0.5, 0.4, 0.3, 0.2]])).tolist() == [2, 1]
    # the other arm, on the frames of one stage (needle_reach has one: the whole episode)
    args = ["--checkpoint", str(ckpt), "--data-dir", str(tmp_path / "data"), "--split", "train", "--episodes", "1",
            "--every", "3", "--samples", "1", "--threads", "1"]
    assert script.main(args)["per_k_median_mm"] == summary["per_k_median_mm"]  # the noise is seeded: a rerun is the same
    right = script.main(args + ["--arm", "right", "--stage", "reach"])
    assert "stage reach (right TCP target, mm)" in capsys.readouterr().out
    assert right["arm"] == "right" and right["per_k_median_mm"][0] != summary["per_k_median_mm"][0]
    with pytest.raises(SystemExit):
        script.main(args + ["--stage", "resection"])
    assert "--stage 'resection' is not a stage of --task needle_reach (['reach'])" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        script.main(args + ["--oracle-estimate"])
    assert "predicts in the 'state' frame, not the estimated one" in capsys.readouterr().err
    # a policy in the estimated object frame, given the frames' recorded labels instead of its head's estimate
    from tdhd_rl.envs.tasks import SUITES

    pos = (0, 1, 2, 7, 8, 9)
    estimate = save_policy(make_policy({**tiny, "keypoints_per_view": 4, "localization_weight": 1.0, "localization_dim": 9,
                                        "delta_reference": "estimate", "delta_action_dims": pos,
                                        "delta_state_dims": SUITES["needle"].object_frame_dims(pos)},
                                       tokenizer=TOKENIZER, seed=0), tmp_path / "estimate.pt")
    args[1] = str(estimate)
    own, oracle = script.main(args), script.main(args + ["--oracle-estimate"])
    assert not own["oracle_estimate"] and oracle["oracle_estimate"] and "the recorded labels as its estimate" in capsys.readouterr().out
    assert oracle["per_k_median_mm"][0] != own["per_k_median_mm"][0]  # (an untrained head's estimate is not the labels)


def test_reach_approach_reports_the_closest_approach(tmp_path, capsys):
    from tdhd_rl.envs.tasks import instructions
    from tdhd_rl.language import InstructionTokenizer
    from tdhd_rl.modules import make_policy, save_policy

    script = load_script("reach_approach")
    ckpt = save_policy(make_policy({"horizon": 8, "num_steps": 2, "width": 32, "expert_width": 16, "depth": 1,
                                    "heads": 2, "head_dim": 8}, tokenizer=InstructionTokenizer(instructions()), seed=0),
                       tmp_path / "p.pt")
    summary = script.main(["--checkpoint", str(ckpt), "--episodes", "1", "--s", "8", "--threads", "1"])
    row = summary["episodes"][0]
    assert "closest" in capsys.readouterr().out
    # an untrained policy does not reach; the closest approach is a real distance, split into xy and z
    assert not row["reached"] and row["steps"] == 150
    assert row["closest_mm"] == pytest.approx((row["xy_mm"] ** 2 + row["z_mm"] ** 2) ** 0.5, rel=1e-6)
    assert row["xy_mm"] == pytest.approx((row["x_mm"] ** 2 + row["y_mm"] ** 2) ** 0.5, rel=1e-6)
    # the scripted expert on the same seed reaches, within a millimetre of the midpoint in xy
    expert = script.main(["--checkpoint", str(ckpt), "--episodes", "1", "--s", "8", "--expert", "--threads", "1"])
    assert expert["driver"] == "expert" and expert["episodes"][0]["reached"] and expert["episodes"][0]["xy_mm"] < 1.5
    assert expert["mean_offset_xy_mm"] == [expert["episodes"][0]["x_mm"], expert["episodes"][0]["y_mm"]]
    assert row["estimate_xy_mm"] == []  # an absolute-frame policy makes no estimate
    # a policy in the estimated object frame: its estimate's error at each of its 150 / 25 replans
    from tdhd_rl.testing import tiny_policy_config

    cfg = tiny_policy_config(variant="pi0", image_size=[16, 16], stem_channels=[8, 16], keypoints_per_view=4, horizon=25,
                             localization_weight=1.0, localization_dim=9, delta_reference="estimate",
                             delta_action_dims=[0, 1, 2, 7, 8, 9], delta_state_dims=[0, 1, 2, 0, 1, 2],
                             estimate_cameras=["left_wrist"])
    ckpt = save_policy(make_policy(cfg, tokenizer=InstructionTokenizer(instructions()), seed=0), tmp_path / "e.pt")
    trained = script.main(["--checkpoint", str(ckpt), "--episodes", "1", "--s", "25", "--threads", "1"])
    row = trained["episodes"][0]
    assert trained["estimate_cameras"] == ["left_wrist"]
    assert len(row["estimate_xy_mm"]) == 6 and min(row["estimate_xy_mm"]) > 0
    assert "its estimate's xy error at the replans" in capsys.readouterr().out
    # the reference made from every view's estimate instead of the trained ones (none here: all)
    other = script.main(["--checkpoint", str(ckpt), "--episodes", "1", "--s", "25", "--threads", "1", "--estimate-cameras"])
    assert other["estimate_cameras"] == [] and len(other["episodes"][0]["estimate_xy_mm"]) == 6
    assert other["episodes"][0]["estimate_xy_mm"][0] != row["estimate_xy_mm"][0]  # the same first view, another estimate
    with pytest.raises(SystemExit):
        script.main(["--checkpoint", str(ckpt), "--estimate-cameras", "top"])
    with pytest.raises(SystemExit):  # an absolute-frame policy has no estimate to re-make
        script.main(["--checkpoint", str(tmp_path / "p.pt"), "--estimate-cameras", "exterior"])


def test_demo_localization_measures_a_localization_policy(tmp_path, capsys, tiny_policy_config):
    from tdhd_rl.collect import run as collect
    from tdhd_rl.modules import make_policy, save_policy

    collect(dict(suite="needle", tasks=["needle"], episodes_per_task=1, train_fraction=1.0, out_dir=str(tmp_path / "data"),
                 image_size=[16, 16], seed=0, max_attempts=3, workers=1))
    config = tiny_policy_config(variant="pi0", image_size=[16, 16], stem_channels=[8, 16], keypoints_per_view=4,
                                localization_weight=1.0, localization_dim=9)
    ckpt = save_policy(make_policy(config, tokenizer=TOKENIZER, seed=0), tmp_path / "p.pt")
    script = load_script("demo_localization")
    summary = script.main(["--checkpoint", str(ckpt), "--data-dir", str(tmp_path / "data"), "--split", "train",
                           "--episodes", "1", "--every", "4", "--threads", "1", "--json", str(tmp_path / "d.json")])
    out = capsys.readouterr().out
    assert "head xy error, reset" in out and "shift of the measured left TCP" in out
    phases = summary["head_error_xy_mm"]
    assert phases["reset"]["frames"] == 1 and phases["first stage"]["frames"] > 0 and phases["after it"]["frames"] > 0
    assert all(len(p["median"]) == 3 for p in phases.values())  # one per camera
    assert summary["aim_xy_mm"] and all(a["median_norm"] > 0 for a in summary["aim_xy_mm"].values())
    assert len(summary["head_shift_ratio"]) == 3 and (tmp_path / "d.json").is_file()
    ckpt = save_policy(make_policy(tiny_policy_config(), tokenizer=TOKENIZER, seed=0), tmp_path / "plain.pt")
    with pytest.raises(SystemExit):  # no localization head
        script.main(["--checkpoint", str(ckpt), "--data-dir", str(tmp_path / "data"), "--split", "train"])


def test_localization_error_degrades_the_expert_reach(tmp_path, capsys):
    script = load_script("localization_error")
    plot = tmp_path / "reach.png"
    summary = script.main(["--sigmas-mm", "0", "30", "--episodes", "1", "--modes", "persistent", "--plot", str(plot),
                           "--json", str(tmp_path / "reach.json"), "--band-mm", "3", "6"])
    exact, off = summary["results"]["persistent"]
    # the expert that knows where the needle is reaches it; one 30 mm off (per axis) never does
    assert exact["reached"] == 1 and exact["mean_steps"] < 150
    assert off["reached"] == 0 and off["mean_steps"] == 150
    assert off["median_error_mm"] == pytest.approx(30 * (2 * np.log(2)) ** 0.5)
    assert "median error" in capsys.readouterr().out
    with Image.open(plot) as im:
        assert im.size[0] > 100
    with pytest.raises(SystemExit):
        script.main(["--sigmas-mm", "-1"])


def test_localization_error_of_a_policys_head(tmp_path, capsys):
    from tdhd_rl.envs.tasks import instructions
    from tdhd_rl.language import InstructionTokenizer
    from tdhd_rl.modules import make_policy, save_policy
    from tdhd_rl.testing import tiny_policy_config

    script = load_script("localization_error")
    cfg = tiny_policy_config(variant="pi0", image_size=[16, 16], stem_channels=[8, 16], keypoints_per_view=4,
                             localization_weight=1.0, localization_dim=9)
    ckpt = save_policy(make_policy(cfg, tokenizer=InstructionTokenizer(instructions()), seed=0), tmp_path / "p.pt")
    row = script.main(["--checkpoint", str(ckpt), "--cameras", "left_wrist", "--episodes", "1", "--s", "50",
                       "--json", str(tmp_path / "h.json")])
    # an untrained head's estimate (identity label statistics: about the origin) is far off: the expert misses
    detail = row["episodes_detail"][0]
    assert row["reached"] == 0 and detail["steps"] == 150 and len(detail["errors_mm"]) == 3
    assert row["median_error_mm"] > 10 and row["cameras"] == ["left_wrist"]
    assert "the estimate's xy error" in capsys.readouterr().out and (tmp_path / "h.json").is_file()
    with pytest.raises(SystemExit, match="not among the policy's cameras"):
        script.main(["--checkpoint", str(ckpt), "--cameras", "top"])


def test_rollout_trace_follows_the_arm_relative_to_the_point(tmp_path, capsys):
    from tdhd_rl.envs.tasks import instructions
    from tdhd_rl.language import InstructionTokenizer
    from tdhd_rl.modules import make_policy, save_policy

    script = load_script("rollout_trace")
    cfg = {"horizon": 8, "num_steps": 2, "width": 32, "expert_width": 16, "depth": 1, "heads": 2, "head_dim": 8,
           "observation": "state", "tracked_dim": 9}
    ckpt = save_policy(make_policy(cfg, tokenizer=InstructionTokenizer(instructions()), seed=0), tmp_path / "p.pt")
    summary = script.main(["--checkpoint", str(ckpt), "--task", "needle_pick", "--episodes", "1", "--s", "4", "--verbose",
                           "--counters", "grasped"])
    ep = summary["episodes"][0]
    out = capsys.readouterr().out
    assert "tcp-point=" in out and "seed 1000: FAIL" in out
    # the privileged counters at the episode's end (and at each closure), no estimate for a tracked-state policy
    assert set(ep["final"]) == {"grasped"} and all(set(c) == {"grasped"} for _, _, c in ep["closes"])
    assert ep["estimate_mm"] == [] and "its estimate" not in out
    assert sum(ep["closed_for"]) == sum(r["jaw_command"] < script.CLOSED for r in ep["trace"])
    assert script.closed_runs([0.5, 0.0, 0.1, 0.5, 0.0, 0.5, 0.0]) == [2, 1, 1]
    assert ep["steps"] == len(ep["trace"]) and ep["trace"][0]["k"] == 0 and ep["trace"][4]["k"] == 0
    # the pick starts where the expert's reach left the jaws: above the grasp point, within a few mm
    assert 0 < ep["trace"][0]["tcp_mm"][2] < 10 and all(abs(v) < 3 for v in ep["trace"][0]["tcp_mm"][:2])
    # the policy's noise is seeded with the episode's seed: an episode is the same whichever episodes ran before it
    second = script.main(["--checkpoint", str(ckpt), "--task", "needle_pick", "--episodes", "2", "--s", "4"])["episodes"][1]
    alone = script.main(["--checkpoint", str(ckpt), "--task", "needle_pick", "--episodes", "1", "--s", "4",
                         "--seed", "1001"])["episodes"][0]
    assert second["seed"] == alone["seed"] == 1001 and second["trace"] == alone["trace"]
    with pytest.raises(KeyError, match=r"--counters \['nothing'\] are not privileged entries of needle_pick"):
        script.main(["--checkpoint", str(ckpt), "--task", "needle_pick", "--episodes", "1", "--s", "4", "--counters", "nothing"])
    with pytest.raises(KeyError, match="--point 'nowhere' is not a privileged entry of needle_pick"):
        script.main(["--checkpoint", str(ckpt), "--task", "needle_pick", "--episodes", "1", "--s", "4", "--point", "nowhere"])


def test_stage_routed_eval_sends_each_stage_to_its_checkpoint(tmp_path, capsys):
    from tdhd_rl.envs.tasks import instructions
    from tdhd_rl.language import InstructionTokenizer
    from tdhd_rl.modules import make_policy, save_policy

    script = load_script("stage_routed_eval")
    cfg = {"horizon": 8, "num_steps": 2, "width": 32, "expert_width": 16, "depth": 1, "heads": 2, "head_dim": 8,
           "observation": "state", "tracked_dim": 9}
    tok = InstructionTokenizer(instructions())
    a = save_policy(make_policy(cfg, tokenizer=tok, seed=0), tmp_path / "a.pt")
    b = save_policy(make_policy(cfg, tokenizer=tok, seed=1), tmp_path / "b.pt")
    metrics = script.main(["--checkpoint", str(a), "--route", f"pick={b}", "--env", "needle_pick", "--episodes", "2",
                           "--s", "4", "--out", str(tmp_path / "routed")])
    assert metrics["episodes"] == 2 and (tmp_path / "routed" / "episodes.csv").exists()
    assert "routed pick=" in capsys.readouterr().out
    # the router calls the pick's policy for pick observations only
    import torch
    from tdhd_rl import keys
    from tdhd_rl.envs import make_env
    from tdhd_rl.modules import load_policy
    pa, pb = load_policy(a), load_policy(b)
    router = script.StageRoutedPolicy({make_env("needle_pick", observation="state").instructions[0]: pb}, pa)
    env = make_env("needle_pick", observation="state", seed=0)
    td = env.reset().unsqueeze(0)
    for p in (pa, pb):
        p.sampler.generator.manual_seed(5)
    out = router(td.clone())[keys.SAMPLES]
    assert out.shape == (1, pa.num_samples, 8, 14) and bool(torch.isfinite(out).all())
    for p, same in ((pb, True), (pa, False)):  # the pick observation went to b, in the env's units
        p.sampler.generator.manual_seed(5)
        res = p(td.clone())
        own = p.unnormalizer().to_env_space(res[keys.SAMPLES][:, 0], res)
        assert torch.equal(out[:, 0], own) is same
    with pytest.raises(SystemExit, match="expected STAGE=CKPT"):
        script.main(["--checkpoint", str(a), "--route", "lift=x", "--env", "needle", "--out", str(tmp_path / "x")])


def test_chunk_mlp_probe_trains_and_evaluates(tmp_path, capsys):
    from tdhd_rl.collect import run as collect

    collect(dict(suite="needle", tasks=["needle"], episodes_per_task=2, train_fraction=0.5, out_dir=str(tmp_path / "data"),
                 observation="state", seed=0, max_attempts=3, workers=1))
    script = load_script("chunk_mlp_probe")
    summary = script.main(["--data-dir", str(tmp_path / "data"), "--tasks", "needle", "--prediction", "sample",
                           "--steps", "20", "--batch-size", "16", "--episodes", "1", "--out", str(tmp_path / "probe")])
    assert "needle: chunk MLP (sample), fixed s = 25" in capsys.readouterr().out
    assert set(summary["rates"]) >= {"reach", "pick", "regrasp", "e2e"}
    assert all(v > 0 for v in summary["k0_left_error_mm"].values())
    assert (tmp_path / "probe" / "probe.json").exists() and (tmp_path / "probe" / "episodes.csv").exists()
    with pytest.raises(SystemExit):
        script.main(["--data-dir", str(tmp_path / "data"), "--tasks", "needle,tissue", "--out", str(tmp_path / "x")])


def test_chunk_mlp_probe_sample_head_lands_on_its_last_prediction():
    import torch

    script = load_script("chunk_mlp_probe")
    model = script.ChunkMLP(5, 4, 3, "sample", width=16)
    x = torch.randn(2, 5)
    g = torch.Generator().manual_seed(0)
    out = model.sample(x, g)
    z = torch.randn(2, 4, 3, generator=torch.Generator().manual_seed(0))
    for i in range(script.NUM_STEPS - 1):
        tau = torch.tensor(1.0 - i / script.NUM_STEPS)
        z = z - (z - model.head(x, z, tau)) / tau / script.NUM_STEPS
    last = model.head(x, z, torch.tensor(1.0 / script.NUM_STEPS))  # the last step from tau = 1/N lands on it
    torch.testing.assert_close(out, last, rtol=1e-4, atol=1e-5)


def test_view_resolution_puts_the_precision_in_the_left_wrist_at_the_reach(tmp_path, capsys):
    import json
    import math

    script = load_script("view_resolution")
    out = tmp_path / "views.json"
    result = script.main(["--suite", "needle", "--episodes", "2", "--sizes", "64", "128", "--out", str(out)])
    assert json.loads(out.read_text()) == json.loads(json.dumps(result))
    table = result["table"]
    ext, wrist = table["reach/exterior"], table["reach/left_wrist"]
    assert ext["in_view"] == 1.0 and wrist["in_view"] == 1.0 and wrist["episodes"] == 2
    # the left wrist camera is close to the needle when its jaws reach it: finer than the exterior view
    assert wrist["depth_m"] < 0.5 * ext["depth_m"]
    expected = 2 * ext["depth_m"] * math.tan(math.radians(result["fov_deg"]) / 2) / 64 * 1000
    assert ext["mm_per_px@64"] == pytest.approx(expected)
    assert ext["mm_per_px@128"] == pytest.approx(expected / 2)
    assert wrist["px_per_2mm@64"] > 1 > ext["px_per_2mm@64"]
    assert "reach/left_wrist" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        script.main(["--episodes", "0"])


def test_rollout_trace_reports_the_estimate_of_the_arms_reference(tmp_path, capsys):
    from tdhd_rl.envs.tasks import SUITES, instructions
    from tdhd_rl.language import InstructionTokenizer
    from tdhd_rl.modules import make_policy, save_policy
    from tdhd_rl.testing import tiny_policy_config

    script = load_script("rollout_trace")
    pos = (0, 1, 2, 7, 8, 9)
    cfg = {**tiny_policy_config(variant="pi0", image_size=[16, 16], stem_channels=[8, 16], num_steps=2),
           "keypoints_per_view": 4, "localization_weight": 1.0, "localization_dim": 9, "delta_reference": "estimate",
           "delta_action_dims": pos, "delta_state_dims": SUITES["needle"].object_frame_dims(pos)}
    policy = make_policy(cfg, tokenizer=InstructionTokenizer(instructions()), seed=0)
    assert script.estimate_dims(policy, "left") == [0, 1, 2] and script.estimate_dims(policy, "right") == [0, 1, 2]
    ckpt = save_policy(policy, tmp_path / "p.pt")
    ep = script.main(["--checkpoint", str(ckpt), "--task", "needle_pick", "--episodes", "1", "--s", "8"])["episodes"][0]
    # one estimate (x, y, z of the midpoint estimate minus the grasp point, mm) per replan
    assert len(ep["estimate_mm"]) == -(-ep["steps"] // 8) and all(len(e) == 3 for e in ep["estimate_mm"])
    assert "its estimate of the left arm's reference - left_grasp_point" in capsys.readouterr().out
    # the simulator's labels in place of the head's estimate: the reference is the midpoint itself
    oracle = script.main(["--checkpoint", str(ckpt), "--task", "needle_pick", "--episodes", "1", "--s", "8",
                          "--point", "midpoint", "--oracle-estimate"])["episodes"][0]
    assert np.abs(np.array(oracle["estimate_mm"])).max() < 0.01
    assert np.abs(np.array(ep["estimate_mm"])).max() > 1  # (an untrained head's estimate is far off)
    state_ckpt = tmp_path / "state.pt"
    save_policy(make_policy({"horizon": 8, "num_steps": 2, "width": 32, "expert_width": 16, "depth": 1, "heads": 2, "head_dim": 8,
                             "observation": "state", "tracked_dim": 9}, tokenizer=InstructionTokenizer(instructions()), seed=0),
                state_ckpt)
    with pytest.raises(SystemExit):
        script.main(["--checkpoint", str(state_ckpt), "--task", "needle_pick", "--oracle-estimate"])
    assert "predicts in the 'state' frame, not the estimated one" in capsys.readouterr().err
