"""Gradient steps per second of the authors' public DMGDP code (DiffPoGAN, github.com/jensen-Shen-Li/DMGDP3,
`agents/diffpogan.py`) with its halfcheetah-medium-v2 settings from `run.py` (T = 5, VP schedule, batch
256, policy_freq 2, gn 9, lambda 1), on random data of the same shapes as `dmgdp bench train-step`
(obs 17, act 6), one torch thread, median of rounds. Only its `agent.train` is timed.
    git clone https://github.com/jensen-Shen-Li/DMGDP3 /tmp/DMGDP3
    .venv/bin/python reports/onestep-vs-chain/public_train_step.py /tmp/DMGDP3 [STEPS [ROUNDS]]"""

import sys
import time

import numpy as np
import torch


def main(checkout: str, steps: int = 100, rounds: int = 5) -> None:
    sys.path.insert(0, checkout)  # its agents/ and utils/ (and the tabulate.py its logger imports)
    from agents.diffpogan import DiffpoGAN
    from utils.data_sampler import Data_Sampler

    torch.set_num_threads(1)
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    n, obs, act = 100_000, 17, 6
    data = {"observations": rng.standard_normal((n, obs)).astype(np.float32),
            "actions": rng.uniform(-1, 1, (n, act)).astype(np.float32),
            "next_observations": rng.standard_normal((n, obs)).astype(np.float32),
            "rewards": rng.standard_normal(n).astype(np.float32), "terminals": np.zeros(n, np.float32)}
    agent = DiffpoGAN(state_dim=obs, action_dim=act, max_action=1.0, device="cpu", discount=0.99, tau=0.005,
                      beta_schedule="vp", n_timesteps=5, LA=1.0, lr=3e-4, grad_norm=9.0, policy_freq=2,
                      target_kl=0.06, LA_min=0, early_stop=True)
    sampler = Data_Sampler(data, "cpu")
    agent.train(sampler, iterations=10, training_iters=0, batch_size=256)  # warm-up
    rates = []
    for _ in range(rounds):
        start = time.perf_counter()
        agent.train(sampler, iterations=steps, training_iters=0, batch_size=256)
        rates.append(steps / (time.perf_counter() - start))
    print(f"public DMGDP code (DiffPoGAN): {float(np.median(rates)):.1f} gradient steps/s (batch 256, obs {obs}, "
          f"act {act}, T 5, 1 thread, median of {rounds} rounds of {steps}); rounds {[round(r, 1) for r in rates]}")


if __name__ == "__main__":
    main(sys.argv[1], *(int(a) for a in sys.argv[2:]))
