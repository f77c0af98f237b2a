# tuning round 3: the learning-rate schedule for both algorithms. Round 1 tried a constant
# learning rate for dql only (dql-constlr: +11 on halfcheetah-medium); the two leading settings of
# rounds 1-2 (every-step actor update) get it here, one trial each per dataset, tuning seed 0, the
# same budget. Together with rounds 1 and 2, each algorithm has had 7 trials.
name: tuning-3-cpu-small
datasets: [d4rlgen/hopper/medium-v0, d4rlgen/halfcheetah/medium-v0]
seeds: [0]
steps: 8000
variants:
  dql-d1-constlr: {algo: dql, policy_delay: 1, lr_decay: false}
  dmgdp-A-d1-constlr: {algo: dmgdp, score_weight: 0.1, gp_weight: 1.0, disc_lr: 3.0e-4, confidence: batch,
                       confidence_min: 0.5, confidence_max: 2.0, policy_delay: 1, lr_decay: false}
set: {eval_every: 4000, eval_episodes: 5, checkpoint_every: 2000, log_every: 500}
cpus_per_trial: 1
max_concurrent: 1
