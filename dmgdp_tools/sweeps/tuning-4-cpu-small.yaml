# tuning round 4: the control round 3 left open. With the chosen defaults the batch
# confidence ratio sits at its floor 0.5, so dmgdp's BC term weighs half of dql's. Is its lead on
# halfcheetah-medium the discriminator's, or only the lighter BC term? dql with lambda 0.5 (the BC
# weight dmgdp effectively has) against dmgdp whose ratio cannot fall below 1 (BC never lighter than
# dql's), both with round 3's every-step actor and constant learning rate; tuning seed 0, same budget.
name: tuning-4-cpu-small
datasets: [d4rlgen/halfcheetah/medium-v0]
seeds: [0]
steps: 8000
variants:
  dql-d1-constlr-lam0.5: {algo: dql, policy_delay: 1, lr_decay: false, lam: 0.5}
  dmgdp-A-d1-constlr-floor1: {algo: dmgdp, score_weight: 0.1, gp_weight: 1.0, disc_lr: 3.0e-4, confidence: batch,
                              confidence_min: 1.0, confidence_max: 2.0, policy_delay: 1, lr_decay: false}
set: {eval_every: 4000, eval_episodes: 5, checkpoint_every: 2000, log_every: 500}
cpus_per_trial: 1
max_concurrent: 1
