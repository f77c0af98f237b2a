"""What the stacked discriminator has learnt (issue 13, item 3): is S_D a second, stricter BC?

D sees neighbouring pairs (s, a, s', a'). With deterministic dynamics (s, s') fixes a, so a D that
works could judge a by inverse dynamics, and S_D would then pull pi(s) towards the data's action
like a BC term. This probe measures it on a trained `dmgdp` checkpoint, on data pairs (has_next):

- D on the real pair, on the training's generated pair (s, pi(s), s', pi(s')), and on real pairs with
  one part changed: a + N(0, sigma^2) (clipped to the action box), a from another row, s' and a'
  from another row;
- whether D uses s' to judge a: AUROC(real vs a + noise) with the true s', against the same with both
  pairs given another row's (s', a') (the dynamics then say nothing about a);
- the direction of S_D's pull on the first action slot, cos(grad_a S_D, a - pi(s)), beside alpha Q's
  cos(grad_a Q_1, a - pi(s)): near 1, the term points at the data's action (BC); near 0, elsewhere.

A checkpoint trained with `disc_pair: neighbour` is probed on its own pair form: the second pair is
(s_n, a_n), the nearest state of another episode with its action, in place of (s', a') throughout,
and the pull is also measured towards the neighbour's action, cos(grad_a S_D, a_n - pi(s)).

    python reports/disc-probe/disc_probe.py CHECKPOINT [CHECKPOINT ...] [--rows 4096] [--seed 0]

Prints a table per checkpoint and one JSON line per checkpoint.
"""
from __future__ import annotations

import argparse
import json

import torch

from dmgdp_core import losses
from dmgdp_core.checkpoint import agent_from_checkpoint
from dmgdp_core.data import Normalizer, load_dataset
from dmgdp_core.replay import ReplayBuffer
from dmgdp_runtime.scores import auroc

SIGMAS = (0.05, 0.1, 0.2, 0.4)


def _cosine(u: torch.Tensor, v: torch.Tensor) -> float:
    return float(torch.nn.functional.cosine_similarity(u, v, dim=-1).mean())


def probe(path: str, rows: int, seed: int) -> dict:
    torch.manual_seed(seed)
    agent, payload = agent_from_checkpoint(path)
    agent.eval()
    transitions, _ = load_dataset(agent.config.dataset)
    buffer = ReplayBuffer(transitions, Normalizer.from_dict(payload["normalizer"]), pair=agent.config.disc_pair)
    b = buffer.sample(rows, torch.Generator().manual_seed(seed))
    keep = b.mask > 0  # rows with D's second pair (every row for the neighbour form)
    s, a, s2, a2 = b.obs[keep], b.act[keep], b.pair_obs[keep], b.pair_act[keep]
    perm = torch.randperm(len(s))
    D = agent.discriminator

    with torch.no_grad():
        pi, pi2 = agent.actor.sample(torch.cat([s, s2])).chunk(2)
        real = D(s, a, s2, a2)
        cases = {"generated (s, pi(s), s', pi(s'))": D(s, pi, s2, pi2),
                 "pi(s) in the first slot only": D(s, pi, s2, a2),
                 "a from another row": D(s, a[perm], s2, a2),
                 "(s', a') from another row": D(s, a, s2[perm], a2[perm])}
        noisy = {sigma: (a + sigma * torch.randn_like(a)).clamp(-1, 1) for sigma in SIGMAS}
        for sigma, a_noisy in noisy.items():
            cases[f"a + noise, sigma {sigma}"] = D(s, a_noisy, s2, a2)
        # the same noise, with the dynamics cut: both pairs get another row's successor
        real_cut = D(s, a, s2[perm], a2[perm])
        uses_successor = {sigma: (auroc(real.numpy(), cases[f"a + noise, sigma {sigma}"].numpy()),
                                  auroc(real_cut.numpy(), D(s, a_noisy, s2[perm], a2[perm]).numpy()))
                          for sigma, a_noisy in noisy.items()}

    # the pull of S_D and of Q on the first action slot, at the policy's own actions
    slot = pi.clone().requires_grad_(True)
    score = losses.policy_score(D(s, slot, s2, pi2), agent.config.score_c).sum()
    grad_score, = torch.autograd.grad(score, slot)
    slot = pi.clone().requires_grad_(True)
    grad_q, = torch.autograd.grad(agent.critic.q1_value(s, slot).sum(), slot)
    towards_data = a - pi

    result = {
        "checkpoint": path, "dataset": agent.config.dataset, "disc_pair": agent.config.disc_pair,
        "step": int(payload.get("step", -1)), "rows": len(s),
        "d_real": float(real.mean()),
        "d": {name: float(v.mean()) for name, v in cases.items()},
        "auroc_real_vs": {name: auroc(real.numpy(), v.numpy()) for name, v in cases.items()},
        "auroc_noise_true_vs_cut_successor": {str(k): v for k, v in uses_successor.items()},
        "mean_sq_distance_pi_to_data_action": float(towards_data.pow(2).sum(-1).mean()),
        "mean_sq_noise_per_sigma": {str(sg): sg ** 2 * a.shape[1] for sg in SIGMAS},
        "cos_grad_score_to_data_action": _cosine(grad_score, towards_data),
        "cos_grad_score_to_pair_action": _cosine(grad_score, a2 - pi),
        "cos_grad_q_to_data_action": _cosine(grad_q, towards_data),
        "cos_grad_score_grad_q": _cosine(grad_score, grad_q),
    }
    return result


def _print(r: dict) -> None:
    print(f"\n{r['checkpoint']} ({r['dataset']}, step {r['step']}, {r['rows']} data pairs,"
          f" D's second pair: {r['disc_pair']})")
    print(f"  D(real) {r['d_real']:.3f}; mean |pi(s) - a|^2 {r['mean_sq_distance_pi_to_data_action']:.3f}")
    print(f"  {'pair':<36} {'mean D':>7} {'AUROC real vs it':>17}")
    for name, d in r["d"].items():
        print(f"  {name:<36} {d:>7.3f} {r['auroc_real_vs'][name]:>17.3f}")
    print("  AUROC real vs a + noise: with the row's own second pair | with another row's on both sides")
    for sigma, (true, cut) in r["auroc_noise_true_vs_cut_successor"].items():
        print(f"    sigma {sigma:<5} (E|noise|^2 {r['mean_sq_noise_per_sigma'][sigma]:.3f}): {true:.3f} | {cut:.3f}")
    print(f"  cos(grad_a S_D, a - pi(s)) {r['cos_grad_score_to_data_action']:.3f};"
          f" cos(grad_a Q_1, a - pi(s)) {r['cos_grad_q_to_data_action']:.3f};"
          f" cos(grad_a S_D, grad_a Q_1) {r['cos_grad_score_grad_q']:.3f};"
          f" cos(grad_a S_D, a2 - pi(s)) {r['cos_grad_score_to_pair_action']:.3f} (a2: the second pair's action)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", nargs="+")
    parser.add_argument("--rows", type=int, default=4096)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    results = [probe(path, args.rows, args.seed) for path in args.checkpoints]
    for r in results:
        _print(r)
    for r in results:
        print(json.dumps(r))


if __name__ == "__main__":
    main()
