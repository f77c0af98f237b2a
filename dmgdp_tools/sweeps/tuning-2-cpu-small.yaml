# tuning round 2, from round 1's diagnostics: in dmgdp-A the batch confidence ratio sat at
# its floor 0.5, so the BC term had half of dql's weight, and the S_D term's gradient was about half
# of the Q term's. Is the gain over dql the discriminator's, or only a lighter BC term? Two dql
# settings with lambda = 0.5 against two dmgdp-A settings whose ratio cannot go below 1 (BC never
# lighter than dql's), on the tuning seed 0 at the same budget.
name: tuning-2-cpu-small
datasets: [d4rlgen/hopper/medium-v0]
seeds: [0]
steps: 8000
variants:
  dql-lam0.5: {algo: dql, lam: 0.5}
  dql-d1-lam0.5: {algo: dql, lam: 0.5, policy_delay: 1}
  dmgdp-A-floor1: {algo: dmgdp, score_weight: 0.1, gp_weight: 1.0, disc_lr: 3.0e-4, confidence: batch,
                   confidence_min: 1.0, confidence_max: 2.0}
  dmgdp-A-d1-floor1: {algo: dmgdp, score_weight: 0.1, gp_weight: 1.0, disc_lr: 3.0e-4, confidence: batch,
                      confidence_min: 1.0, confidence_max: 2.0, policy_delay: 1}
set: {eval_every: 4000, eval_episodes: 5, checkpoint_every: 2000, log_every: 500}
cpus_per_trial: 1
max_concurrent: 1
