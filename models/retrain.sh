#!/usr/bin/env bash
# Retrain and re-export a shipped model with TrainConfig's current defaults, the
# model card's recipe in one command. Resumable: run it again after a kill (or in a new session with
# the run folder copied back) and training continues from the last checkpoint.
#
#   bash models/retrain.sh dmgdp          # or dql; about 5.5 h (dmgdp) of one AVX2 EPYC core
#   bash models/retrain.sh dmgdp-onestep  # the one-step student (actor=onestep, K = 1), about 2.5 h
#   bash models/retrain.sh dmgdp-served   # the student of the dmgdp chain as served (dmgdp distill
#                                         # --set distill_sampler=served) and its fp16 form (make demo's
#                                         # model, dmgdp quantize --precision fp16), after the chain's
#                                         # own recipe; about 1 h once the chain is there (its run folder,
#                                         # checkpoint included, is reports/onestep-serving/teacher-hc-medium-dmgdp:
#                                         # copy it to runs/hc-medium-dmgdp to skip the chain)
#
# STEPS, RUN_ROOT and MODELS override the length (>= 100000 for a shipped model), where the run
# folder goes and where the model is written; THREADS=2 trains a lone run 1.3-1.7x faster on two
# cores (`dmgdp bench train-step --threads N`; threads may change on a resume). Run from the
# repository root after `make setup`.
set -euo pipefail
name=${1:?usage: bash models/retrain.sh dmgdp|dql|dmgdp-onestep|dmgdp-served}
steps=${STEPS:-100000}
run=${RUN_ROOT:-runs}/hc-medium-$name
model=${MODELS:-models}/halfcheetah-medium-$name.onnx
algo=${name%-onestep}
algo=${algo%-served}
extra=()
# the one-step student's K is 1 (TrainConfig.candidates unset); beta from reports/onestep-tuning-cpu-small
if [ "$name" != "$algo" ]; then extra=(--set actor=onestep --set distill_weight="${BETA:-1.0}"); fi
threads=${THREADS:-1}
export MINARI_DATASETS_PATH=${MINARI_DATASETS_PATH:-$PWD/../shared/datasets} OMP_NUM_THREADS=$threads
dmgdp=.venv/bin/dmgdp

resume=()
if [ -f "$run/checkpoint.pt" ]; then resume=(--resume); fi
if [ "$name" = dmgdp-served ]; then
    teacher=${RUN_ROOT:-runs}/hc-medium-dmgdp/checkpoint.pt
    # the chain first (its recipe resumes too; its model goes beside the runs, not over the shipped
    # chain), unless its finished run is here
    if ! [ -f "${teacher%/*}/eval-onnx.txt" ]; then MODELS=${RUN_ROOT:-runs}/models bash "$0" dmgdp; fi
    $dmgdp distill "$teacher" --run-dir "$run" --steps "$steps" --seed 0 --eval-every 25000 --eval-episodes 3 \
        --set checkpoint_every=5000 --set threads="$threads" --set distill_sampler=served "${resume[@]}"
else
$dmgdp train --dataset d4rlgen/halfcheetah/medium-v0 --algo "$algo" --steps "$steps" --run-dir "$run" \
    --seed 0 --eval-every 25000 --eval-episodes 3 --set checkpoint_every=5000 --set threads="$threads" \
    "${extra[@]}" "${resume[@]}"
fi
mkdir -p "$(dirname "$model")"
$dmgdp export "$run/checkpoint.pt" --out "$model" --verify  # the checkpoint's K; bounds and OOD calibration in
$dmgdp eval "$model" --episodes 10 --seed 100 | tee "$run/eval-onnx.txt"
$dmgdp bench ood --model "$model" --episodes 3 | tee "$run/bench-ood.txt"
if [ "$name" = dmgdp-served ]; then  # fp16 weights: half the bytes per action, written if its score holds
    $dmgdp quantize "$model" --out "${model%.onnx}-fp16.onnx" --precision fp16 --episodes 10 --seed 100 \
        | tee "$run/quantize-fp16.txt"
    $dmgdp eval "${model%.onnx}-fp16.onnx" --episodes 10 --seed 100 | tee "$run/eval-fp16.txt"
    sha256sum "${model%.onnx}-fp16.onnx"
fi
sha256sum "$run/checkpoint.pt" "$model"
