"""The denoiser head through torch.compile (policy.set_compiled): same chunks, state that pickles, the apps' switch."""
import copy
import pickle

import pytest
import torch
from tensordict.nn import TensorDictSequential

from tdhd_rl import keys
from tdhd_rl.config_schema import DeployConfig, EvaluateConfig
from tdhd_rl.modules import compiled, make_policy
from tests.test_evaluate import tiny_checkpoint  # noqa: F401  (the fixture)
from tests.test_policy import TINY, TOKENIZER, observations


def chunks(policy, obs, noise):
    td = obs.clone()
    td[keys.NOISE_IN] = noise
    with torch.inference_mode():
        return policy(td)[keys.SAMPLES]


@pytest.mark.parametrize("family", ["flow", pytest.param("octo", marks=pytest.mark.slow)])
def test_compiled_head_gives_the_eager_chunks(family):
    """The Euler loop (flow) and DDIM (octo) with the head compiled give the eager chunks to float32
    rounding, for K = 2 (the TDHD pair) from the same noises."""
    eager = make_policy({**TINY, "family": family, "num_samples": 2}, tokenizer=TOKENIZER, seed=0).eval()
    fast = copy.deepcopy(eager).set_compiled(True)
    assert fast.compiled and not eager.compiled
    obs = observations(2)
    noise = torch.randn(2, 2, TINY["horizon"], 14, generator=torch.Generator().manual_seed(1))
    expected, got = chunks(eager, obs, noise), chunks(fast, obs, noise)
    assert fast.sampler.expert._compiled_head is not None  # the compiled path ran
    assert not torch.equal(got, torch.zeros_like(got))
    torch.testing.assert_close(got, expected, rtol=1e-4, atol=1e-5)
    # off again: the eager head, bit for bit
    assert torch.equal(chunks(fast.set_compiled(False), obs, noise), expected)


@pytest.mark.slow
def test_compiled_policy_pickles_without_its_compiled_function():
    """A collector's worker gets the policy pickled: the flag travels, the compiled function does
    not (compiled again there, on its first chunk)."""
    policy = make_policy({**TINY, "num_samples": 1}, tokenizer=TOKENIZER, seed=0).eval().set_compiled(True)
    obs = observations(1)
    noise = torch.randn(1, 1, TINY["horizon"], 14, generator=torch.Generator().manual_seed(2))
    before = chunks(policy, obs, noise)
    copied = pickle.loads(pickle.dumps(policy))
    assert copied.compiled and copied.sampler.expert._compiled_head is None
    torch.testing.assert_close(chunks(copied, obs, noise), before, rtol=1e-4, atol=1e-5)


def test_set_compiled_refuses_a_non_bool():
    policy = make_policy(TINY, tokenizer=TOKENIZER, seed=0)
    with pytest.raises(TypeError, match="set_compiled takes True or False, got 'yes'"):
        policy.set_compiled("yes")


def test_the_apps_switch_refuses_a_module_without_a_compiled_path():
    router = TensorDictSequential(make_policy(TINY, tokenizer=TOKENIZER, seed=0))
    with pytest.raises(TypeError, match=r"compile=true compiles a FlowMatchingPolicy's denoiser head; TensorDictSequential"):
        compiled(router, key="compile")


def test_compile_is_off_by_default_in_the_apps():
    assert EvaluateConfig.compile is False and DeployConfig.compile is False


@pytest.mark.slow
def test_evaluate_with_compile_runs_the_same_episodes(tiny_checkpoint, tmp_path):
    """``compile=true`` is an execution detail: TDHD's divergences, executed lengths and rates are
    those of the eager run on the same seeds (to float32 rounding)."""
    import csv

    import numpy as np

    from tdhd_rl.evaluate import evaluate
    from tests.test_evaluate import eval_cfg

    runs = {}
    for flag in (False, True):
        out = tmp_path / str(flag)
        metrics = evaluate(eval_cfg(tiny_checkpoint, out, "tdhd", episodes=2, compile=flag,
                                    **{"strategy.s_max": 10, "video.episodes": 0}))
        lens = [int(r["exec_len"]) for r in csv.DictReader((out / "chunks.csv").open())]
        runs[flag] = metrics["rates"], lens, np.load(out / "divergence.npy")
    assert runs[True][:2] == runs[False][:2]
    np.testing.assert_allclose(runs[True][2], runs[False][2], rtol=1e-4, atol=1e-5)


@pytest.mark.slow
def test_compiled_head_under_rtc_guidance():
    """Real-time chunking's guided loop differentiates through the head: compiled, it gives the
    eager guided chunks (the randomized expert amplifies rounding, as in test_rtc)."""
    from tdhd_rl.modules import euler_integrate
    from tests.test_rtc import guidance_inputs, perturbed_expert, random_expert_inputs

    expert = perturbed_expert("pi05")
    noise, kv, mask, state = random_expert_inputs(expert, 2, 2)
    target, weights = guidance_inputs(expert, 2)
    with torch.inference_mode():
        eager = euler_integrate(expert, noise, kv, mask, state, 5, guidance=(target, weights, 5.0))
        got = euler_integrate(expert.set_compiled(True), noise, kv, mask, state, 5, guidance=(target, weights, 5.0))
    assert expert._compiled_head is not None
    torch.testing.assert_close(got, eager, rtol=1e-3, atol=3e-3)


def test_deploy_builds_a_compiled_policy():
    """deploy's compile=true reaches the policy it builds (compiled lazily: building compiles nothing)."""
    from tdhd_rl.deploy import build
    from tests.test_hardware_apps import CKPT, cfg_of

    for flag in (False, True):
        env, policy = build(cfg_of("deploy", ["env.backend=sim", "env.name=needle_reach", f"checkpoint={CKPT}",
                                              f"compile={str(flag).lower()}"]))
        env.close()
        assert policy.compiled is flag and policy.sampler.expert._compiled_head is None
