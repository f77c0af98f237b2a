#!/usr/bin/env bash
# The training step of each form beside the authors' public DMGDP code, one run on one machine (a quiet
# one: nothing else CPU-bound beside it), one torch thread:
#   git clone https://github.com/jensen-Shen-Li/DMGDP3 /tmp/DMGDP3
#   bash reports/onestep-vs-chain/train-step.sh /tmp/DMGDP3 > reports/onestep-vs-chain/train-step.txt 2>&1
set -euo pipefail
public=${1:?usage: train-step.sh PUBLIC_DMGDP_CHECKOUT}
cd "$(dirname "$0")/../.."
export OMP_NUM_THREADS=1
echo "# $(date -u +%FT%TZ) $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2) ($(nproc --all) cores);" \
     "flags: $(grep -o -w 'avx512_bf16\|amx_bf16\|avx512_vnni' /proc/cpuinfo | sort -u | tr '\n' ' ')"
echo "# public code at $(git -C "$public" rev-parse --short HEAD)"
.venv/bin/dmgdp bench train-step --algo dmgdp --precision fp32 --actor both --steps 100 | grep -v '^{'
.venv/bin/dmgdp bench train-step --algo dql --precision fp32 --actor both --steps 100 | grep -v '^{'
.venv/bin/python reports/onestep-vs-chain/public_train_step.py "$public" 100 5
