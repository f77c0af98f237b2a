# tuning on a mixture: the leading setting of each algorithm after rounds 1-3, on data from
# two policies of clearly different quality, where a policy that models several modes should gain most.
# The dataset is made here first (runs/datasets, git-ignored), by these commands:
#   export MINARI_DATASETS_PATH=$PWD/runs/datasets
#   dmgdp collect --env HalfCheetah-v5 --dataset-id mix/halfcheetah/policy-v0 --transitions 50000 \
#       --model models/halfcheetah-medium-dmgdp.onnx --seed 1          # normalised score 52.4
#   dmgdp collect --env HalfCheetah-v5 --dataset-id mix/halfcheetah/random-v0 --transitions 50000 --seed 2   # -0.1
#   dmgdp combine-datasets --dataset-id mix/halfcheetah/policy-random-v0 mix/halfcheetah/policy-v0 mix/halfcheetah/random-v0
name: tuning-mix-cpu-small
datasets: [runs/datasets/mix/halfcheetah/policy-random-v0]
seeds: [0]
steps: 8000
variants:
  dql-d1-constlr: {algo: dql, policy_delay: 1, lr_decay: false}
  dmgdp-A-d1-constlr: {algo: dmgdp, score_weight: 0.1, gp_weight: 1.0, disc_lr: 3.0e-4, confidence: batch,
                       confidence_min: 0.5, confidence_max: 2.0, policy_delay: 1, lr_decay: false}
set: {eval_every: 4000, eval_episodes: 5, checkpoint_every: 2000, log_every: 500}
cpus_per_trial: 1
max_concurrent: 1
