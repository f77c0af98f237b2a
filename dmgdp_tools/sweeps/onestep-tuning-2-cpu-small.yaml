# The second round of the student's distillation weight beta, below the first round's range [1, 10]
# (FQL sweeps its alpha over 0.03-10): a smaller beta lets the Q term choose more, where the chain's
# advantage at K = 50 is its critic's choice among candidates. Same protocol and budget as round 1
# (onestep-tuning-cpu-small): two more values for each algorithm that gets a student, tuning seed 0,
# halfcheetah-medium, 8000 steps, served at K = 1.
#   dmgdp sweep onestep-tuning-2-cpu-small --sequential
name: onestep-tuning-2-cpu-small
datasets: [d4rlgen/halfcheetah/medium-v0]
seeds: [0]
steps: 8000
variants:
  dmgdp-onestep-b0.3: {algo: dmgdp, actor: onestep, distill_weight: 0.3}
  dmgdp-onestep-b0.1: {algo: dmgdp, actor: onestep, distill_weight: 0.1}
  dql-onestep-b0.3: {algo: dql, actor: onestep, distill_weight: 0.3}
  dql-onestep-b0.1: {algo: dql, actor: onestep, distill_weight: 0.1}
set: {eval_every: 4000, eval_episodes: 5, checkpoint_every: 2000, log_every: 500}
cpus_per_trial: 1
max_concurrent: 1
