# The paper's Table 1 budget (1M gradient steps, 5 seeds, D4RL locomotion and AntMaze) for a GPU
# cluster: dmgdp sweep table1-paper --address ray://HEAD:10001. Datasets by Minari id; download them
# on the cluster first (minari download ...), or point MINARI_DATASETS_PATH at a shared copy.
name: table1-paper
datasets:
  - mujoco/halfcheetah/medium-v0
  - mujoco/hopper/medium-v0
  - mujoco/walker2d/medium-v0
  - mujoco/halfcheetah/medium-replay-v0
  - mujoco/hopper/medium-replay-v0
  - mujoco/walker2d/medium-replay-v0
  - mujoco/halfcheetah/expert-v0
  - mujoco/hopper/expert-v0
  - mujoco/walker2d/expert-v0
  - D4RL/antmaze/umaze-v1
  - D4RL/antmaze/umaze-diverse-v1
  - D4RL/antmaze/medium-play-v1
  - D4RL/antmaze/medium-diverse-v1
  - D4RL/antmaze/large-play-v1
  - D4RL/antmaze/large-diverse-v1
algos: [dmgdp, dql]
seeds: [0, 1, 2, 3, 4]
steps: 1000000
set: {device: cuda, eval_every: 50000, eval_episodes: 10}
cpus_per_trial: 2
gpus_per_trial: 0.5
