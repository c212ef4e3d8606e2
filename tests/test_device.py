"""The ``device`` key: the policy on the device, the envs and the execution stack on the CPU.

Everything here runs on a CPU (``device="cpu"`` passed explicitly, and the checks that catch a
device mix-up without a GPU); the tests marked ``cuda`` run where torch sees a GPU
(``benchmarks/gpu_check.sh`` runs them with the GPU benchmarks).
"""
import pytest
import torch

from tdhd_rl import keys
from tdhd_rl.config_schema import EvaluateConfig, TrainConfig, check_device, checked
from tests.test_evaluate import eval_cfg, tiny_checkpoint  # noqa: F401 (fixture)
from tests.test_policy import TOKENIZER
from tests.test_train import cfg as train_cfg, data_dir  # noqa: F401 (fixture)

cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA build of torch and a GPU")


def _devices(td) -> set:
    return {v.device for v in td.values(True, True) if isinstance(v, torch.Tensor)}


# -- the config key -----------------------------------------------------------------------------
def test_device_defaults_to_cpu_and_names_a_bad_value():
    assert checked(TrainConfig, {"out_dir": "runs/x"})["device"] == checked(EvaluateConfig, {})["device"] == "cpu"
    check_device("cpu")
    with pytest.raises(ValueError, match=r"device must name a torch device .*got 'gpu'"):
        checked(EvaluateConfig, {"device": "gpu"})
    with pytest.raises(ValueError, match=r"device must be 'cpu' or a cuda device .*got 'meta'"):
        checked(TrainConfig, {"out_dir": "runs/x", "device": "meta"})


@pytest.mark.skipif(torch.cuda.is_available(), reason="CUDA is available here")
@pytest.mark.parametrize("schema", [TrainConfig, EvaluateConfig])
def test_cuda_without_cuda_is_a_clear_error(schema):
    with pytest.raises(ValueError, match=r"device='cuda' but torch.cuda.is_available\(\) is False: install a CUDA "
                                         r"build of torch \(make test TORCH_SPEC=...\) or set device=cpu"):
        checked(schema, {"out_dir": "runs/x", "device": "cuda"})


# -- device mix-ups a CPU can catch ----------------------------------------------------------
def test_execution_stack_keeps_its_own_action_statistics(tiny_policy_config):
    """The unnormalizer runs on the env's device: moving the policy (to a GPU, or here to another
    dtype, which a CPU can show) must leave the stack's statistics where they are."""
    from tdhd_rl.modules import make_policy
    from tdhd_rl.transforms import FixedHorizon, UnnormalizeChunk, execution_stack

    policy = make_policy(tiny_policy_config(), tokenizer=TOKENIZER, seed=0)
    stack = execution_stack(policy, FixedHorizon(5))
    unnormalize = next(t for t in stack if isinstance(t, UnnormalizeChunk))
    assert unnormalize.normalizer is not policy.action_normalizer
    torch.testing.assert_close(unnormalize.normalizer.stats(), policy.action_normalizer.stats())
    policy.double()
    assert unnormalize.normalizer.mean.dtype == torch.float32
    stack.double()
    assert policy.action_normalizer.mean.dtype == torch.float64 and policy.encoder.state_normalizer.mean.dtype == torch.float64


def test_policy_outputs_live_where_its_weights_are(tiny_policy_config):
    from tdhd_rl.language import InstructionTokenizer
    from tdhd_rl.modules import make_policy
    from tdhd_rl.testing import MockDualArmEnv
    from tdhd_rl.testing.mock_env import _INSTRUCTIONS

    policy = make_policy(tiny_policy_config(image_size=[16, 16], stem_channels=[8, 16]),
                         tokenizer=InstructionTokenizer(_INSTRUCTIONS), seed=0).eval()
    policy.to("cpu")
    with torch.no_grad():
        out = policy(MockDualArmEnv(batch_size=[2], seed=0, image_size=16).reset())
    assert out[keys.SAMPLES].device == out[keys.NOISE].device == next(policy.parameters()).device


def test_evaluate_collector_runs_the_policy_on_the_device_and_stores_on_the_cpu(tiny_checkpoint, tmp_path):  # noqa: F811
    from tdhd_rl.evaluate import ENV_DEVICE, build, make_collector, validate
    from tdhd_rl.modules import load_policy

    cfg = validate(eval_cfg(tiny_checkpoint, tmp_path, "fixed", **{"strategy.s": 5, "video.episodes": 0, "device": "cpu"}))
    policy = load_policy(cfg["checkpoint"]).eval().to(cfg["device"])
    strategy, makers = build(cfg, policy)
    collector = make_collector(cfg, policy, strategy, makers)
    assert collector.policy_device == torch.device(cfg["device"])
    assert collector.env_device == collector.storing_device == ENV_DEVICE
    with torch.no_grad():
        batch = next(iter(collector))
    collector.shutdown()
    assert batch.device == ENV_DEVICE and _devices(batch) == {ENV_DEVICE}


# -- the apps with device="cpu" ----------------------------------------------------------------
def test_train_and_evaluate_with_device_cpu(data_dir, tiny_checkpoint, tmp_path):  # noqa: F811
    from tdhd_rl.evaluate import evaluate
    from tdhd_rl.modules import load_policy
    from tdhd_rl.train import CHECKPOINT, POLICY, Trainer

    result = Trainer(train_cfg(data_dir, tmp_path / "run", steps=2, device="cpu")).run()
    assert result["step"] == 2
    state = torch.load(tmp_path / "run" / CHECKPOINT, weights_only=True)
    assert _devices_of(state) == {torch.device("cpu")}
    load_policy(tmp_path / "run" / POLICY)
    metrics = evaluate(eval_cfg(tiny_checkpoint, tmp_path / "eval", "fixed", **{"strategy.s": 5, "video.episodes": 0},
                                episodes=2, device="cpu"))
    assert metrics["episodes"] == 2


def _devices_of(obj) -> set:
    if isinstance(obj, torch.Tensor):
        return {obj.device}
    if isinstance(obj, dict):
        obj = list(obj.values())
    if isinstance(obj, (list, tuple)):
        return set().union(*(_devices_of(v) for v in obj)) if obj else set()
    return set()


# -- on a GPU ------------------------------------------------------------------------------------
@cuda
def test_sampler_noise_on_cuda_is_the_cpu_draw(tiny_policy_config):
    """The sampler's generator is a CPU one: the noise is drawn there and moved, so a GPU run
    integrates the same noise a CPU run with the same seed does."""
    from tdhd_rl.modules import make_policy

    cpu = make_policy(tiny_policy_config(), tokenizer=TOKENIZER, seed=0)
    gpu = make_policy(tiny_policy_config(), tokenizer=TOKENIZER, seed=0).to("cuda")
    a, b = cpu.sampler.draw_noise(3, "cpu"), gpu.sampler.draw_noise(3, "cuda")
    assert b.device.type == "cuda"
    torch.testing.assert_close(a, b.cpu(), rtol=0, atol=0)


@cuda
def test_train_on_cuda_resumes_and_loads_on_cpu(data_dir, tmp_path):  # noqa: F811
    from tdhd_rl.modules import load_policy
    from tdhd_rl.train import CHECKPOINT, POLICY, Trainer

    run = tmp_path / "run"
    trainer = Trainer(train_cfg(data_dir, run, steps=6, device="cuda"))
    assert next(trainer.policy.parameters()).device.type == "cuda"
    assert trainer.run(until=3)["step"] == 3
    # the files hold CPU tensors: they load without map_location
    assert _devices_of(torch.load(run / CHECKPOINT, weights_only=True)) == {torch.device("cpu")}
    assert _devices_of(torch.load(run / POLICY, weights_only=True)) == {torch.device("cpu")}
    policy = load_policy(run / POLICY)
    assert next(policy.parameters()).device.type == "cpu"
    # a run started on the GPU resumes on the CPU, and the other way round
    resumed = Trainer(train_cfg(data_dir, run, steps=6, device="cpu"))
    assert resumed.step == 3 and resumed.run()["step"] == 6
    back = Trainer(train_cfg(data_dir, run, steps=9, device="cuda"))
    assert back.step == 6 and back.run()["step"] == 9


@cuda
def test_evaluate_on_cuda(tiny_checkpoint, tmp_path):  # noqa: F811
    import csv

    from tdhd_rl.evaluate import evaluate

    for collector in ("single", "multi_sync"):
        metrics = evaluate(eval_cfg(tiny_checkpoint, tmp_path / collector, "tdhd", **{"strategy.s_max": 10, "video.episodes": 0},
                                    episodes=2, device="cuda", collector=collector))
        assert metrics["episodes"] == 2
        rows = list(csv.DictReader((tmp_path / collector / "chunks.csv").open()))
        assert rows and all(1 <= int(r["exec_len"]) <= 10 for r in rows)
