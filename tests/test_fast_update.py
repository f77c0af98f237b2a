"""The optimised gradient step computes the same thing as the plain one (a guard on the maths of the speed-ups).

Tolerance: losses and parameters agree to 1e-4 (absolute and relative) after 12 steps. The two
paths differ only by float32 rounding (the split first layer, the exp-form Mish, the chain over
[s; s'] as one batch, and with `compile` inductor's fused reverse-step arithmetic), which Adam's
normalised updates keep at the 1e-6 level per step.
"""

import copy

import pytest
import torch

from dmgdp_core.agent import Agent
from dmgdp_core.bench import synthetic_transitions
from dmgdp_core.config import TrainConfig
from dmgdp_core.data import Normalizer
from dmgdp_core.replay import ReplayBuffer
from dmgdp_core.networks import mish
from tests.reference_update import reference_update

STEPS = 12


@pytest.mark.filterwarnings("ignore:Seems like:UserWarning")
@pytest.mark.parametrize("algo, sampler, compiled", [
    ("dmgdp", "posterior", False), ("dql", "posterior", False), ("dmgdp-noconf", "posterior", False),
    ("dmgdp", "literal", False), pytest.param("dmgdp", "posterior", True, marks=pytest.mark.slow)])
def test_fast_update_matches_the_plain_reference(algo, sampler, compiled):
    torch.manual_seed(0)
    config = TrainConfig(algo=algo, steps=100, hidden_dim=64, disc_hidden=(64, 48), ema_start=4, ema_every=2,
                         sampler=sampler, compile=compiled)
    transitions = synthetic_transitions(17, 6, size=2000, episode_len=100)
    buffer = ReplayBuffer(transitions, Normalizer.fit(transitions.observations))
    fast = Agent(config, 17, 6)
    plain = copy.deepcopy(fast)
    gen = torch.Generator().manual_seed(1)
    for step in range(STEPS):
        batch = buffer.sample(64, gen)
        torch.manual_seed(100 + step)
        fast_metrics = fast.update(batch)
        torch.manual_seed(100 + step)
        plain_metrics = reference_update(plain, batch)
        assert plain_metrics.keys() <= fast_metrics.keys()
        for name, value in plain_metrics.items():
            torch.testing.assert_close(fast_metrics[name], value, rtol=1e-4, atol=1e-4, msg=f"{name} at step {step}")
    for (name, p_fast), p_plain in zip(fast.named_parameters(), plain.parameters()):
        torch.testing.assert_close(p_fast, p_plain, rtol=1e-4, atol=1e-4, msg=name)
    # the runs really moved: the check is not comparing two copies of the initial weights
    assert fast.actor.denoiser.body[0].weight.sub(Agent(config, 17, 6).actor.denoiser.body[0].weight).abs().max() > 1e-3


@pytest.mark.parametrize("path", ["native", "torch"])
def test_fast_mish_matches_aten_in_value_and_gradient(path, monkeypatch):
    from dmgdp_core import networks

    if path == "torch":
        monkeypatch.setattr(networks, "mish_library", lambda: None)
    else:
        assert networks.mish_library() is not None, "the C kernel did not build on this machine"
    x = torch.cat([torch.linspace(-100, 100, 2001), torch.randn(1000) * 3]).requires_grad_(True)
    y = mish(x)
    (g,) = torch.autograd.grad(y.sum(), x)
    x_ref = x.detach().clone().requires_grad_(True)
    y_ref = torch.nn.functional.mish(x_ref)
    (g_ref,) = torch.autograd.grad(y_ref.sum(), x_ref)
    torch.testing.assert_close(y, y_ref, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(g, g_ref, rtol=1e-5, atol=1e-5)
    assert torch.isfinite(y).all() and torch.isfinite(g).all()


@pytest.mark.parametrize("path", ["native", "torch"])
def test_bfloat16_mish_is_the_float_result_rounded_once(path, monkeypatch):
    """Every one of the 65536 bfloat16 inputs (the native kernel is a table over them): value and
    gradient equal aten's float32 result rounded to bfloat16, to one bfloat16 step (2^-8 relative)."""
    from dmgdp_core import networks

    if path == "torch":
        monkeypatch.setattr(networks, "mish_library", lambda: None)
    every = torch.arange(-32768, 32768, dtype=torch.int32).to(torch.int16).view(torch.bfloat16)
    x = every[torch.isfinite(every) & (every.float().abs() < 1e30)].clone().requires_grad_(True)
    y = mish(x)
    (g,) = torch.autograd.grad(y, x, torch.ones_like(y))
    assert y.dtype == g.dtype == torch.bfloat16
    x32 = x.detach().float().requires_grad_(True)
    y32 = torch.nn.functional.mish(x32)
    (g32,) = torch.autograd.grad(y32.sum(), x32)
    torch.testing.assert_close(y.float(), y32.bfloat16().float(), rtol=2 ** -8, atol=1e-30)
    torch.testing.assert_close(g.float(), g32.bfloat16().float(), rtol=2 ** -7, atol=1e-6)
    nan = torch.tensor([float("nan")], dtype=torch.bfloat16, requires_grad=True)
    assert torch.isnan(mish(nan)).all()


@pytest.mark.filterwarnings("ignore:Seems like:UserWarning")
def test_bf16_update_tracks_fp32():
    """precision=bf16 runs the same step under autocast: losses stay within bfloat16's few-percent
    error of the float32 run's, and parameters (float32 in both) stay float32."""
    torch.manual_seed(0)
    transitions = synthetic_transitions(17, 6, size=2000, episode_len=100)
    buffer = ReplayBuffer(transitions, Normalizer.fit(transitions.observations))
    agents = {}
    for precision in ("fp32", "bf16"):
        torch.manual_seed(0)
        agents[precision] = Agent(TrainConfig(algo="dmgdp", steps=100, hidden_dim=64, disc_hidden=(64, 48),
                                              precision=precision), 17, 6)
    gen = torch.Generator().manual_seed(1)
    largest_difference = 0.0
    for step in range(6):
        batch = buffer.sample(64, gen)
        metrics = {}
        for precision, agent in agents.items():
            torch.manual_seed(100 + step)
            metrics[precision] = agent.update(batch)
        for name in {"losses/critic_loss", "losses/disc_loss", "losses/bc_loss_unweighted"} & metrics["fp32"].keys():
            torch.testing.assert_close(metrics["bf16"][name].float(), metrics["fp32"][name], rtol=5e-2, atol=5e-3,
                                       msg=f"{name} at step {step}")
            largest_difference = max(largest_difference, (metrics["bf16"][name] - metrics["fp32"][name]).abs().item())
    assert largest_difference > 1e-5, "the bf16 run computed exactly the float32 numbers: autocast was not on"
    assert all(p.dtype == torch.float32 for p in agents["bf16"].parameters())
