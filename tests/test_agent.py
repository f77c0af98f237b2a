"""One update of every variant, the confidence weight in the update, acting, and state round trips."""

import io

import numpy as np
import pytest
import torch

from dmgdp_core.agent import Agent
from dmgdp_core.bench import synthetic_transitions
from dmgdp_core.config import ALGORITHMS, TrainConfig, parse_overrides, parse_task, task_preset
from dmgdp_core.data import Normalizer
from dmgdp_core.replay import ReplayBuffer, episode_ids, neighbour_rows


def small_config(algo: str, **kw) -> TrainConfig:
    return TrainConfig(algo=algo, hidden_dim=32, disc_hidden=(32, 32), batch_size=64, steps=100, **kw)


@pytest.fixture
def buffer():
    t = synthetic_transitions(5, 2, size=2000, episode_len=50)
    return ReplayBuffer(t, Normalizer.fit(t.observations))


@pytest.mark.parametrize("algo", sorted(ALGORITHMS))
def test_every_variant_updates_with_finite_losses(algo, buffer):
    torch.manual_seed(0)
    agent = Agent(small_config(algo), 5, 2)
    gen = torch.Generator().manual_seed(0)
    before = [p.clone() for p in agent.actor.parameters()]
    for _ in range(4):
        metrics = agent.update(buffer.sample(64, gen))
    assert all(torch.isfinite(v).all() for v in metrics.values())
    assert any(not torch.equal(a, b) for a, b in zip(before, agent.actor.parameters()))
    spec = ALGORITHMS[algo]
    assert ("losses/disc_loss" in metrics) == spec.use_discriminator
    actions = agent.act(buffer.sample(3, gen).obs, candidates=7)
    assert actions.shape == (3, 2) and actions.abs().max() <= 1


def test_policy_delay_updates_the_actor_every_d_steps(buffer):
    agent = Agent(small_config("dql", policy_delay=3), 5, 2)
    gen = torch.Generator().manual_seed(0)
    actor_steps = ["losses/actor_loss" in agent.update(buffer.sample(64, gen)) for _ in range(6)]
    assert actor_steps == [True, False, False, True, False, False]


def test_confidence_weight_enters_the_dmgdp_update_and_not_the_ablation(buffer):
    """A ratio pinned to 1.7 by its bounds weighs the BC term of every sample with a second pair by 1.7;
    the ablation's weight is 1 and its BC term the unweighted one."""
    gen = torch.Generator().manual_seed(0)
    batch = buffer.sample(64, gen)
    pinned = Agent(small_config("dmgdp", confidence_min=1.7, confidence_max=1.7), 5, 2).update(batch)
    without = Agent(small_config("dmgdp-noconf"), 5, 2).update(batch)
    # samples without a second pair (an episode's end) keep weight 1 (losses.confidence_weight)
    expected = torch.where(batch.mask > 0, 1.7, 1.0).mean().item()
    assert (batch.mask == 0).any() and pinned["disc/confidence"].item() == pytest.approx(expected)
    assert pinned["losses/bc_loss_unweighted"].item() < pinned["losses/bc_loss"].item() \
        < 1.7 * pinned["losses/bc_loss_unweighted"].item()
    assert without["disc/confidence"].item() == pytest.approx(1.0)
    assert without["losses/bc_loss"].item() == pytest.approx(without["losses/bc_loss_unweighted"].item(), rel=1e-6)


def test_ema_actor_copies_before_ema_start_then_averages(buffer):
    agent = Agent(small_config("bc", ema_start=5, ema_every=1), 5, 2)
    gen = torch.Generator().manual_seed(0)
    for _ in range(3):
        agent.update(buffer.sample(64, gen))
    for p, q in zip(agent.actor.parameters(), agent.actor_target.parameters()):
        torch.testing.assert_close(p, q)
    for _ in range(5):
        agent.update(buffer.sample(64, gen))
    assert any(not torch.equal(p, q) for p, q in zip(agent.actor.parameters(), agent.actor_target.parameters()))


def test_training_state_round_trip_continues_identically(buffer):
    torch.manual_seed(0)
    a = Agent(small_config("dmgdp"), 5, 2)
    gen = torch.Generator().manual_seed(0)
    for _ in range(3):
        a.update(buffer.sample(64, gen))
    saved = io.BytesIO()
    torch.save(a.training_state(), saved)  # as a checkpoint does: no tensors shared between a and b
    saved.seek(0)
    b = Agent(small_config("dmgdp"), 5, 2)
    b.load_training_state(torch.load(saved))
    batch = buffer.sample(64, gen)
    torch.manual_seed(7)
    ma = a.update(batch)
    torch.manual_seed(7)
    mb = b.update(batch)
    for k in ma:
        torch.testing.assert_close(ma[k], mb[k])
    for p, q in zip(a.parameters(), b.parameters()):
        torch.testing.assert_close(p, q)


def test_task_presets_and_overrides():
    assert parse_task("d4rlgen/halfcheetah/medium-replay-v0") == ("halfcheetah", "medium-replay")
    assert parse_task("hopper-medium-expert-v2") == ("hopper", "medium-expert")
    assert parse_task("antmaze-umaze-diverse-v2") == ("antmaze", "umaze-diverse")
    assert parse_task("test/hopper/random-v0") is None
    assert task_preset("d4rlgen/halfcheetah/medium-replay-v0")["grad_clip"] == 2.0
    cfg = TrainConfig.for_task("antmaze-large-play-v2", "dmgdp", **parse_overrides(["lam=6", "policy_delay=1"]))
    assert (cfg.lam, cfg.grad_clip, cfg.max_q_backup, cfg.reward_scale, cfg.policy_delay) == (6.0, 10.0, True, 4.0, 1)
    assert cfg.eta == 4.5  # Diffusion-QL's eta weighs the Q term, as in its actor_loss = bc + eta * q
    with pytest.raises(ValueError, match="unknown algo"):
        TrainConfig(algo="sac")
    with pytest.raises(ValueError, match="score_c"):
        TrainConfig(score_c=1.0)
    with pytest.raises(ValueError, match="bad override"):
        parse_overrides(["nonsense=1"])
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg


def test_max_q_backup_targets_the_max_over_sampled_next_actions(buffer):
    agent = Agent(small_config("dql", max_q_backup=True, backup_samples=4), 5, 2)
    b = buffer.sample(64, torch.Generator().manual_seed(0))
    with torch.no_grad():  # the target by hand: max over 4 EMA-actor samples per s', per critic, then the min
        torch.manual_seed(5)
        rpt = b.next_obs.repeat_interleave(4, dim=0)
        q1, q2 = agent.critic_target(rpt, agent.actor_target.sample(rpt))
        target = b.reward + 0.99 * b.not_done * torch.minimum(q1.view(-1, 4).amax(1), q2.view(-1, 4).amax(1))
        c1, c2 = agent.critic(b.obs, b.act)
        want = (c1 - target).pow(2).mean() + (c2 - target).pow(2).mean()
    torch.manual_seed(5)
    metrics, _ = agent._update_critic(b)
    assert metrics["losses/critic_loss"].item() == pytest.approx(want.item(), rel=1e-5)


def test_disc_steps_steps_the_discriminator_that_many_times(buffer):
    batch = buffer.sample(64, torch.Generator().manual_seed(0))
    counts = {}
    for n in (1, 3):
        torch.manual_seed(0)
        agent = Agent(small_config("dmgdp", disc_steps=n), 5, 2)
        agent.update(batch)
        counts[n] = int(agent.disc_opt.state_dict()["state"][0]["step"])
    assert counts == {1: 1, 3: 3}


def test_batch_confidence_is_one_value_and_the_floor_holds(buffer):
    batch = buffer.sample(64, torch.Generator().manual_seed(0))
    torch.manual_seed(0)
    m = Agent(small_config("dmgdp", confidence="batch"), 5, 2).update(batch)
    assert m["disc/confidence_p10"].item() == pytest.approx(m["disc/confidence_p90"].item())
    torch.manual_seed(0)
    m = Agent(small_config("dmgdp", confidence_min=1.5, confidence_max=3.0), 5, 2).update(batch)
    assert m["disc/confidence_p10"].item() >= 1.5 and m["disc/confidence_p90"].item() <= 3.0
    assert {"disc/gap", "losses/disc_adversarial", "losses/disc_penalty"} <= set(m)
    gap = m["disc/d_real"] - m["disc/d_fake"]
    assert m["disc/gap"].item() == pytest.approx(gap.item()) == pytest.approx(-m["losses/disc_adversarial"].item())


def test_actor_term_grad_norms_scale_with_their_weights(buffer):
    batch = buffer.sample(64, torch.Generator().manual_seed(0))
    norms = {}
    for lam, score_weight in ((1.0, 1.0), (2.0, 0.5)):
        torch.manual_seed(0)
        agent = Agent(small_config("dmgdp", lam=lam, score_weight=score_weight), 5, 2)
        torch.manual_seed(1)
        norms[lam] = agent.actor_term_grad_norms(batch)
    assert set(norms[1.0]) == {"grad/actor_q_term", "grad/actor_score_term", "grad/actor_bc_term"}
    assert norms[2.0]["grad/actor_bc_term"] == pytest.approx(2 * norms[1.0]["grad/actor_bc_term"], rel=1e-4)
    assert norms[2.0]["grad/actor_score_term"] == pytest.approx(0.5 * norms[1.0]["grad/actor_score_term"], rel=1e-4)
    assert norms[2.0]["grad/actor_q_term"] == pytest.approx(norms[1.0]["grad/actor_q_term"], rel=1e-4)


def test_heldout_rows_never_reach_a_training_batch():
    t = synthetic_transitions(5, 2, size=500, episode_len=50)
    t.observations[:, 0] = np.arange(500)  # row ids, to see which rows a batch holds
    buf = ReplayBuffer(t, Normalizer(np.zeros(5, np.float32), np.ones(5, np.float32)), holdout=50)
    held = set(buf.heldout_batch().obs[:, 0].int().tolist())
    seen = set(buf.sample(20_000, torch.Generator().manual_seed(0)).obs[:, 0].int().tolist())
    assert len(held) == 50 and not held & seen and len(seen) == 450


def test_the_diffusion_ql_q_term_is_one_critic_over_the_others_magnitude(buffer):
    batch = buffer.sample(64, torch.Generator().manual_seed(0))
    agent = Agent(small_config("dql", q_term="diffusion_ql"), 5, 2)
    fake = agent.actor.sample(batch.obs)
    with torch.no_grad():
        q1, q2 = agent.critic(batch.obs, fake)
        by_hand = {-(q1.mean() / q2.abs().mean()).item(), -(q2.mean() / q1.abs().mean()).item()}
    seen = set()
    for _ in range(20):
        _, terms, _ = agent.actor_objective(batch, fake, None, torch.zeros(64))
        seen.add(min(by_hand, key=lambda v: abs(v - terms["q_loss"].item())))
        assert min(abs(v - terms["q_loss"].item()) for v in by_hand) < 1e-5
    assert seen == by_hand  # both critics get their turn
    _, paper, _ = Agent(small_config("dql"), 5, 2).actor_objective(batch, fake, None, torch.full((64,), 2.0))
    assert paper["q_loss"].requires_grad  # -Q_1(s, pi(s)) / E|2|


def test_edp_estimate_is_a0_from_the_bc_pass_by_hand():
    """EDP's action: a^0 = (a^i - sqrt(1 - abar_i) eps_theta) / sqrt(abar_i), clipped, from the BC pass's own i and eps."""
    agent = Agent(small_config("dql", actor_update="edp"), 5, 2)
    actor, s = agent.actor, torch.randn(64, 5)
    a = torch.rand(64, 2) * 2 - 1
    torch.manual_seed(3)
    bc, estimate = actor.bc_loss_and_estimate(s, a)
    torch.manual_seed(3)  # the same draws, by hand
    i = torch.randint(1, actor.n_timesteps + 1, (64,))
    eps = torch.randn_like(a)
    abar = actor.schedule.alphas_cumprod[i - 1, None]
    a_i = abar.sqrt() * a + (1 - abar).sqrt() * eps
    eps_pred = actor.denoiser(a_i, i, s)
    torch.testing.assert_close(bc, (eps - eps_pred).pow(2).mean(-1), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(estimate, ((a_i - (1 - abar).sqrt() * eps_pred) / abar.sqrt()).clamp(-1, 1),
                               rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("algo", ["dql", "dmgdp"])
def test_edp_actor_step_never_backpropagates_through_the_chain(algo, buffer):
    """With actor_update=edp no sample of the actor's chain carries a graph (dmgdp still samples it for
    D, detached; the critic's target samples the EMA actor), and the actor still learns."""
    batch = buffer.sample(64, torch.Generator().manual_seed(0))
    graphs = []

    def spied(agent):
        chain = agent.actor.sample

        def sample(*args, **kwargs):
            out = chain(*args, **kwargs)
            graphs.append(out.requires_grad)
            return out

        agent.actor.sample = sample
        return agent

    agent = spied(Agent(small_config(algo, actor_update="edp", policy_delay=1), 5, 2))
    before = [p.detach().clone() for p in agent.actor.parameters()]
    metrics = agent.update(batch)
    assert len(graphs) == (algo == "dmgdp") and not any(graphs)
    assert all(torch.isfinite(v).all() for v in metrics.values())
    assert any(not torch.equal(b, p) for b, p in zip(before, agent.actor.parameters()))
    torch.manual_seed(0)
    assert "grad/actor_q_term" in agent.actor_term_grad_norms(batch)
    graphs.clear()
    spied(Agent(small_config(algo, policy_delay=1), 5, 2)).update(batch)
    assert graphs and all(graphs)  # the full-chain variant does back-propagate through it


def test_edp_needs_a_diffusion_policy():
    with pytest.raises(ValueError, match="edp.*diffusion"):
        TrainConfig(algo="gaussian", actor_update="edp")
    with pytest.raises(ValueError, match="actor_update"):
        TrainConfig(actor_update="onestep")


def test_neighbour_rows_are_the_nearest_states_of_other_episodes():
    # two episodes of three 1-D states: each row's nearest state outside its own episode, by hand
    states = np.array([[0.0], [1.0], [2.0], [0.9], [5.0], [2.2]], np.float32)
    has_next = np.array([True, True, False, True, True, False])
    episode = episode_ids(has_next)
    assert episode.tolist() == [0, 0, 0, 1, 1, 1]
    everyone = np.ones(6, bool)
    assert neighbour_rows(states, episode, everyone, chunk=4).tolist() == [3, 3, 5, 1, 2, 2]
    # held-out rows (here 3) are never a neighbour: row 0's nearest of the rest is 2.2, row 1's too
    assert neighbour_rows(states, episode, everyone & (np.arange(6) != 3)).tolist()[:2] == [5, 5]
    with pytest.raises(ValueError, match="two episodes"):
        neighbour_rows(states[:3], episode[:3], everyone[:3])


@pytest.mark.parametrize("pair", ["successor", "neighbour"])
def test_disc_pair_chooses_the_second_pair_that_d_sees(pair):
    t = synthetic_transitions(5, 2, size=400, episode_len=40)
    norm = Normalizer.fit(t.observations)
    buf = ReplayBuffer(t, norm, pair=pair)
    b = buf.sample(64, torch.Generator().manual_seed(0))
    obs = norm.normalize(t.observations)
    if pair == "successor":
        assert torch.equal(b.pair_obs, b.next_obs) and torch.equal(b.pair_act, b.next_act)
        assert b.mask.min() == 0  # an episode's last step has no successor pair
    else:
        nearest = neighbour_rows(obs, episode_ids(t.has_next), np.ones(len(t), bool))
        rows = [int(np.flatnonzero((obs == r.numpy()).all(1))[0]) for r in b.obs]  # synthetic states are distinct
        np.testing.assert_array_equal(b.pair_obs.numpy(), obs[nearest[rows]])
        np.testing.assert_array_equal(b.pair_act.numpy(), t.actions[nearest[rows]])
        assert not np.array_equal(b.pair_obs.numpy(), b.next_obs.numpy()) and b.mask.min() == 1
    # the update's D(real) is D on (s, a, pair_obs, pair_act), computed before D's step
    torch.manual_seed(0)
    agent = Agent(small_config("dmgdp", disc_pair=pair), 5, 2)
    with torch.no_grad():
        by_hand = (agent.discriminator(b.obs, b.act, b.pair_obs, b.pair_act) * b.mask).sum() / b.mask.sum()
    assert agent.update(b)["disc/d_real"].item() == pytest.approx(by_hand.item(), rel=1e-6)


def test_an_unknown_disc_pair_is_refused():
    with pytest.raises(ValueError, match="disc_pair"):
        small_config("dmgdp", disc_pair="previous")


@pytest.mark.parametrize("q_term", ["paper", "diffusion_ql"])
@pytest.mark.parametrize("actor", ["chain", "onestep"])
def test_logging_does_not_change_the_training_stream(q_term, actor, tmp_path):
    """The diagnostics at each log row draw from a fork of the generators: a run logged at every step ends
    with the same parameters as one logged every 20 (every random draw of training is the trainer's)."""
    from tests.helpers import train_tiny

    ends = []
    for log_every in (1, 20):
        ckpt = train_tiny(tmp_path / f"{log_every}", q_term=q_term, actor=actor, log_every=log_every)
        ends.append(torch.load(ckpt, weights_only=True)["agent"]["modules"])
    assert ends[0].keys() == ends[1].keys()
    for name in ends[0]:
        assert torch.equal(ends[0][name], ends[1][name]), name
