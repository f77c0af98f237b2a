# the chain-free actor update (EDP's action approximation, actor_update: edp)
# against the full reverse chain, 30k steps, 2 seeds, halfcheetah-medium and hopper-medium, both
# algorithms. The chain trials have the names, settings and seeds of dmgdp-vs-dql's: copy its finished
# trial folders into runs/sweeps/edp-vs-chain/runs/ first and the workers pass them by.
#   dmgdp sweep edp-vs-chain --sequential     (start two)
name: edp-vs-chain
datasets: [d4rlgen/halfcheetah/medium-v0, d4rlgen/hopper/medium-v0]
seeds: [1, 2]
steps: 30000
variants:
  dmgdp: {algo: dmgdp}
  dmgdp-edp: {algo: dmgdp, actor_update: edp}
  dql: {algo: dql}
  dql-edp: {algo: dql, actor_update: edp}
set: {eval_every: 15000, eval_episodes: 10, checkpoint_every: 2000, log_every: 500}
cpus_per_trial: 1
max_concurrent: 2
