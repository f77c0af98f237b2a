# The comparison: DMGDP with the defaults chosen in reports/tuning-{,2-,3-}cpu-small against
# dql, on fresh seeds (tuning used seed 0), at least 30k gradient steps, 10 final evaluation episodes.
# Both use TrainConfig's defaults: nothing here is tuned for one of them.
#   dmgdp sweep dmgdp-vs-dql --sequential     (one worker per core; the trials are claimed, so start two)
name: dmgdp-vs-dql
datasets: [d4rlgen/halfcheetah/medium-v0, d4rlgen/halfcheetah/medium-replay-v0, d4rlgen/hopper/medium-v0]
algos: [dmgdp, dql]
seeds: [1, 2, 3]
steps: 30000
set: {eval_every: 15000, eval_episodes: 10, checkpoint_every: 2000, log_every: 500}
cpus_per_trial: 1
max_concurrent: 2
