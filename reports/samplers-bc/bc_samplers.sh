#!/bin/bash
# issue 13 item 2: the same bc weights sampled both ways (K = 1, seeds 100-104 = 5 episodes), and the sample fit
cd /work/main
export MINARI_DATASETS_PATH=$PWD/../shared/datasets OMP_NUM_THREADS=1
for ds in "$@"; do
  for sampler in literal posterior; do
    .venv/bin/dmgdp eval runs/tuning/bc/$ds/checkpoint.pt --episodes 5 --seed 100 --candidates 1 --sampler $sampler --sample-fit \
      > runs/tuning/bc/$ds.eval-$sampler.log 2>&1
  done
done
