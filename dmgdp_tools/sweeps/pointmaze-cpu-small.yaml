# offline RL on a goal-reaching, sparse-reward task of our own making (Minari's
# D4RL/pointmaze datasets cannot be downloaded here). The dataset is made first (runs/, git-ignored):
#   dmgdp collect --env PointMaze_UMaze-v3 --controller waypoint --dataset-id pointmaze/umaze-v0 \
#       --transitions 1000000 --root runs/datasets/maze      # BFS waypoints + PD, action noise 0.5
# Every algorithm with TrainConfig's defaults (no preset names PointMaze): nothing tuned for one of them.
#   dmgdp sweep pointmaze-cpu-small --sequential
name: pointmaze-cpu-small
datasets: [runs/datasets/maze/pointmaze/umaze-v0]
algos: [dmgdp, dql, bc]
seeds: [1, 2, 3]
steps: 10000
set: {eval_every: 5000, eval_episodes: 20, checkpoint_every: 2000, log_every: 500}
cpus_per_trial: 1
max_concurrent: 1
