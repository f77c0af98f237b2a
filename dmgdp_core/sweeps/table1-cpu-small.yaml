# Table 1 in miniature: what fits this 2-core CPU in about an hour (2 trials at a time).
name: table1-cpu-small
datasets: [d4rlgen/halfcheetah/medium-v0, d4rlgen/hopper/medium-v0]
algos: [dmgdp, dql]
seeds: [0, 1]
steps: 8000
set: {eval_every: 4000, eval_episodes: 5, checkpoint_every: 2000, log_every: 500}
cpus_per_trial: 1
max_concurrent: 2
