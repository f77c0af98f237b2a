# Table 1 in miniature: what fits this 2-core CPU in about an hour (2 trials at a time).
name: table1-cpu-small
# The PointMaze row (sparse reward, our own data, reports/pointmaze-cpu-small) needs its
# dataset made first: dmgdp collect --env PointMaze_UMaze-v3 --controller waypoint \
#     --dataset-id pointmaze/umaze-v0 --transitions 1000000 --root runs/datasets/maze
# (reports/table1-cpu-small predates that row: it has the two locomotion datasets only).
datasets: [d4rlgen/halfcheetah/medium-v0, d4rlgen/hopper/medium-v0, runs/datasets/maze/pointmaze/umaze-v0]
algos: [dmgdp, dql]
seeds: [0, 1]
steps: 8000
set: {eval_every: 4000, eval_episodes: 5, checkpoint_every: 2000, log_every: 500}
cpus_per_trial: 1
max_concurrent: 2
