#!/usr/bin/env bash
# Copy the sweep's state from runs/ into this report: each finished trial's files into sweep/runs/,
# each unfinished one with its last checkpoint into in-flight/ (a session's runs/ does not outlive it),
# then write the report again. Run from the repository root: bash reports/dmgdp-vs-dql/package.sh
set -euo pipefail
src=runs/sweeps/dmgdp-vs-dql
dst=reports/dmgdp-vs-dql
cp "$src/sweep.json" "$dst/sweep/"
for trial in "$src"/runs/*/; do
    name=$(basename "$trial")
    if grep -q '"done": true' "$trial/result.json" 2>/dev/null; then
        mkdir -p "$dst/sweep/runs/$name"
        cp "$trial"/{config.json,metrics.csv,eval.csv,result.json} "$dst/sweep/runs/$name/"
        if [ -d "$dst/in-flight/$name" ]; then git rm -rq --cached "$dst/in-flight/$name" || true; rm -rf "$dst/in-flight/$name"; fi
    elif [ -f "$trial/checkpoint.pt" ]; then
        mkdir -p "$dst/in-flight/$name"
        for f in checkpoint.pt config.json metrics.csv eval.csv; do  # no eval.csv before the first evaluation
            if [ -f "$trial/$f" ]; then cp "$trial/$f" "$dst/in-flight/$name/"; fi
        done
    fi
done
.venv/bin/dmgdp report "$dst/sweep" --out-dir "$dst" --notes "$dst/notes.md"
