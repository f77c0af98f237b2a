#!/usr/bin/env bash
# Serving figures of the shipped one-step model beside the shipped chain, one run on one machine:
#   bash reports/onestep-serving/run.sh > reports/onestep-serving/figures.txt 2>&1
set -euo pipefail
cd "$(dirname "$0")/../.."
export OMP_NUM_THREADS=1 MINARI_DATASETS_PATH=${MINARI_DATASETS_PATH:-$PWD/../shared/datasets}
d=.venv/bin/dmgdp
onestep=models/halfcheetah-medium-dmgdp-onestep.onnx chain=models/halfcheetah-medium-dmgdp.onnx
echo "# $(date -u +%FT%TZ) $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2) ($(nproc --all) cores);" \
     "flags: $(grep -o -w 'avx512_bf16\|amx_bf16\|avx512_vnni' /proc/cpuinfo | sort -u | tr '\n' ' ')"
echo "# load: $(cut -d' ' -f1-3 /proc/loadavg)"
echo "## bench inference (alternating rounds, one thread)"
$d bench inference --model "$onestep" --model "$chain"
echo "## bench ros, event mode and timer mode at 1 kHz"
$d bench ros --model "$onestep" --requests 2000 --timer-hz 1000 --timer-cycles 5000
echo "## bench ros, 8 robots x 100 Hz: one fleet node against eight single nodes"
$d bench ros --model "$onestep" --robots 8 --rate-hz 100 --seconds 10
echo "## bench train-step, chain against one-step student (dmgdp, fp32)"
$d bench train-step --algo dmgdp --precision fp32 --actor both --steps 100
echo "## bench ood, 24 clean episodes (the windowed score's false alarms), the one-step model's served constants"
$d bench ood --model "$onestep" --episodes 24
echo "## bench ood, 24 clean episodes, the chain (no served windowed score: a CUSUM set on 12, counted on 12)"
$d bench ood --model "$chain" --episodes 24
