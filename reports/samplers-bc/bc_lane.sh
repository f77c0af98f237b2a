#!/bin/bash
# one lane of bc trainings (the sampler comparison of issue 13 item 2); resumable
cd /work/main
export MINARI_DATASETS_PATH=$PWD/../shared/datasets OMP_NUM_THREADS=1
for ds in "$@"; do
  name=$(echo $ds | tr / -)
  .venv/bin/dmgdp train --dataset d4rlgen/$ds --algo bc --steps 10000 --out runs/tuning/bc/$name --eval-every 0 \
     --set checkpoint_every=2000 --set log_every=500 $( [ -f runs/tuning/bc/$name/checkpoint.pt ] && echo --resume ) > runs/tuning/bc/$name.log 2>&1
done
