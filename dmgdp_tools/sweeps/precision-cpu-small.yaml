# bf16 autocast against float32: the same short runs in both precisions, two seeds, so the
# learning curves show whether bfloat16 matmuls change what is learnt. About 30 minutes on 2 cores.
name: precision-cpu-small
datasets: [d4rlgen/hopper/medium-v0]
algos: [dmgdp, dql]
seeds: [0, 1]
grid: {precision: [fp32, bf16]}
steps: 8000
set: {eval_every: 2000, eval_episodes: 5, checkpoint_every: 2000, log_every: 500}
cpus_per_trial: 1
max_concurrent: 2
