# tuning round 1: four dmgdp settings against four dql settings (the same budget), on the
# tuning seed 0, at the budget of table1-cpu-small. Defaults are chosen here; fresh seeds report them.
#   dmgdp         the paper's terms as implemented (gp 10, S_D weight 1, per-sample ratio, D lr 3e-5)
#   dmgdp-public  the authors' public code's three settings: S_D weight 0.01, gp 0.5, batch ratio
#   dmgdp-A       S_D as a regulariser (0.1), gp 1, D at the actor's pace (3e-4), batch ratio in [0.5, 2]
#   dmgdp-A-d1    dmgdp-A with the actor updated every step (official Diffusion-QL)
#   dql           the base method as configured (posterior sampler, cosine lr, policy delay 2)
#   dql-literal   Eq. 10 literal sampler
#   dql-constlr   constant learning rate
#   dql-d1        the actor updated every step (official Diffusion-QL)
name: tuning-cpu-small
datasets: [d4rlgen/hopper/medium-v0, d4rlgen/halfcheetah/medium-v0]
seeds: [0]
steps: 8000
variants:
  dmgdp: {algo: dmgdp}
  dmgdp-public: {algo: dmgdp, score_weight: 0.01, gp_weight: 0.5, confidence: batch}
  dmgdp-A: {algo: dmgdp, score_weight: 0.1, gp_weight: 1.0, disc_lr: 3.0e-4, confidence: batch,
            confidence_min: 0.5, confidence_max: 2.0}
  dmgdp-A-d1: {algo: dmgdp, score_weight: 0.1, gp_weight: 1.0, disc_lr: 3.0e-4, confidence: batch,
               confidence_min: 0.5, confidence_max: 2.0, policy_delay: 1}
  dql: {algo: dql}
  dql-literal: {algo: dql, sampler: literal}
  dql-constlr: {algo: dql, lr_decay: false}
  dql-d1: {algo: dql, policy_delay: 1}
set: {eval_every: 4000, eval_episodes: 5, checkpoint_every: 2000, log_every: 500}
cpus_per_trial: 1
max_concurrent: 2
