# Tables 2 and 3 and Figure 2 in miniature: Gaussian (VAE) policy and no confidence ratio against
# DMGDP, each at three values of lambda, on one dataset, one seed.
name: ablations-cpu-small
datasets: [d4rlgen/hopper/medium-v0]
algos: [dmgdp, dmgdp-noconf, gaussian]
seeds: [0]
grid: {lam: [0.3, 1.0, 3.0]}
steps: 5000
set: {eval_every: 2500, eval_episodes: 5, checkpoint_every: 2500, log_every: 500}
cpus_per_trial: 1
max_concurrent: 2
