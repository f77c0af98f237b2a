#!/usr/bin/env bash
# The policy node's own cost per message and what it serves at 1 kHz and as a fleet, a shipped
# one-step model (MODEL; default the one `make demo` serves), one run on one machine (a quiet one:
# nothing else CPU-bound beside it):
#   bash reports/node-cost/run.sh > reports/node-cost/figures-N.txt 2>&1
set -euo pipefail
cd "$(dirname "$0")/../.."
export OMP_NUM_THREADS=1
d=.venv/bin/dmgdp
onestep=${MODEL:-models/halfcheetah-medium-dmgdp-served-fp16.onnx}
echo "# model: $onestep"
echo "# $(date -u +%FT%TZ) $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2) ($(nproc --all) cores);" \
     "flags: $(grep -o -w 'avx512_bf16\|amx_bf16\|avx512_vnni' /proc/cpuinfo | sort -u | tr '\n' ' ')"
echo "# load: $(cut -d' ' -f1-3 /proc/loadavg)"
echo "## bench inference (one thread)"
$d bench inference --model "$onestep" --iters 3000
echo "## bench ros: event-mode round trip under each executor, reload, timer mode at 1 kHz"
$d bench ros --model "$onestep" --requests 3000 --timer-hz 1000 --timer-cycles 5000
echo "## bench ros, 8 robots x 100 Hz, staggered: a 2 ms batch window, then none (the default for this model)"
$d bench ros --model "$onestep" --robots 8 --rate-hz 100 --seconds 10 --batch-window-s 0.002
$d bench ros --model "$onestep" --robots 8 --rate-hz 100 --seconds 10
echo "## the same, rclpy's SingleThreadedExecutor in the nodes"
$d bench ros --model "$onestep" --robots 8 --rate-hz 100 --seconds 10 --batch-window-s 0 --executor single_threaded
