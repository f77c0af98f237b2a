# The one-step student's distillation weight beta (TrainConfig.distill_weight), the one setting it
# adds: three values for each algorithm that gets a student, tuning seed 0, halfcheetah-medium, served
# at K = 1 (one pass, no critic). The value chosen here is then reported on the fresh seeds 1-3.
#   dmgdp sweep onestep-tuning-cpu-small --sequential     (start two)
name: onestep-tuning-cpu-small
datasets: [d4rlgen/halfcheetah/medium-v0]
seeds: [0]
steps: 8000
variants:
  dmgdp-onestep-b1: {algo: dmgdp, actor: onestep, distill_weight: 1.0}
  dmgdp-onestep-b3: {algo: dmgdp, actor: onestep, distill_weight: 3.0}
  dmgdp-onestep-b10: {algo: dmgdp, actor: onestep, distill_weight: 10.0}
  dql-onestep-b1: {algo: dql, actor: onestep, distill_weight: 1.0}
  dql-onestep-b3: {algo: dql, actor: onestep, distill_weight: 3.0}
  dql-onestep-b10: {algo: dql, actor: onestep, distill_weight: 10.0}
set: {eval_every: 4000, eval_episodes: 5, checkpoint_every: 2000, log_every: 500}
cpus_per_trial: 1
max_concurrent: 1
