# tuning round 5 (not yet run): the experiment reports/dmgdp-vs-dql's notes leave open. With
# the defaults, dmgdp ends below dql on halfcheetah-medium and -medium-replay at 30k steps, its
# confidence ratio at the floor and S_D standing in for half of the BC term. Is S_D's weight the
# reason? dmgdp at S_D weights 0.03 and 0.3 (default 0.1), and, for the same tuning budget, dql at
# Diffusion-QL's own knob eta (the Q term's weight) 0.5 and 2 (default 1). Tuning seed 0, the
# comparison's length, so that a choice made here is then reported on the fresh seeds 1-3.
#   dmgdp sweep tuning-5-cpu-small --sequential     (start two; about 6 hours of one core each here)
name: tuning-5-cpu-small
datasets: [d4rlgen/halfcheetah/medium-v0, d4rlgen/halfcheetah/medium-replay-v0]
seeds: [0]
steps: 30000
variants:
  dmgdp-sd0.03: {algo: dmgdp, score_weight: 0.03}
  dmgdp-sd0.3: {algo: dmgdp, score_weight: 0.3}
  dql-eta0.5: {algo: dql, eta: 0.5}
  dql-eta2: {algo: dql, eta: 2.0}
set: {eval_every: 15000, eval_episodes: 10, checkpoint_every: 2000, log_every: 500}
cpus_per_trial: 1
max_concurrent: 2
