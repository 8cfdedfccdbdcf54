#!/usr/bin/env bash
# Reproduction study: the thesis' comparisons with 8 trials each.
#
#   deploy/reproduce.sh [OUT_DIR]      (default: runs/reproduction)
#
# Runs every comparison with the presets in deploy/experiments, overlays
# their learning curves with `curio plot`, and prints a Markdown table of the
# final eval rewards (mean ± std over trials) to OUT_DIR/results.md.
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:-runs/reproduction}"
trials="${TRIALS:-8}"
threads="${THREADS:-$(nproc)}"
mkdir -p "$out"
cargo build --release -p curio-learner --quiet
curio=target/release/curio

run() {
    local preset=$1
    if [ -f "$out/$preset/summary.json" ]; then
        echo "== $preset: done already"
        return
    fi
    if [ -f "$out/$preset/checkpoint.bin" ]; then
        echo "== $preset: resuming"
        "$curio" resume "$out/$preset" --threads "$threads" --quiet
    else
        echo "== $preset"
        # Without a checkpoint nothing of an earlier attempt can be kept.
        "$curio" run "deploy/experiments/$preset.toml" --trials "$trials" --threads "$threads" \
            --out "$out/$preset" --overwrite --quiet
    fi
}

presets=(reaching-reps reaching-localreps reaching-1d-reps reaching-1d-localreps reaching-localreps-active
         reaching-1d-localreps-linear reaching-1d-localreps-linear-active
         reaching-localreps-eps04 reaching-localreps-active-eps04
         table-tennis-reps table-tennis-active table-tennis-sagg-riac table-tennis-active-explore
         table-tennis-arm-reps table-tennis-arm-active table-tennis-arm-sagg-riac table-tennis-arm-active-explore)
for p in "${presets[@]}"; do run "$p"; done

"$curio" plot "$out/reaching-reps" "$out/reaching-localreps" --out "$out/reaching-2d.png"
"$curio" plot "$out/reaching-1d-reps" "$out/reaching-1d-localreps" --out "$out/reaching-1d.png"
"$curio" plot "$out/reaching-localreps" "$out/reaching-localreps-active" --out "$out/reaching-active.png"
"$curio" plot "$out/table-tennis-reps" "$out/table-tennis-active" "$out/table-tennis-active-explore" \
    "$out/table-tennis-sagg-riac" --out "$out/table-tennis.png"
"$curio" plot "$out/reaching-1d-localreps-linear" "$out/reaching-1d-localreps-linear-active" \
    --out "$out/reaching-1d-linear.png"
"$curio" plot "$out/reaching-localreps-eps04" "$out/reaching-localreps-active-eps04" --out "$out/reaching-eps04.png"
"$curio" plot "$out/table-tennis-arm-reps" "$out/table-tennis-arm-sagg-riac" "$out/table-tennis-arm-active" \
    "$out/table-tennis-arm-active-explore" --out "$out/table-tennis-arm.png"
"$curio" plot --train "$out/table-tennis-arm-reps" "$out/table-tennis-arm-sagg-riac" "$out/table-tennis-arm-active" \
    "$out/table-tennis-arm-active-explore" --out "$out/table-tennis-arm-train.png"

python3 - "$out" "${presets[@]}" <<'PY' > "$out/results.md"
import json, sys, tomllib
out, presets = sys.argv[1], sys.argv[2:]
print("| run | trials | iterations | final eval reward (mean ± std) | wall time |")
print("| --- | ---: | ---: | ---: | ---: |")
for p in presets:
    s = json.load(open(f"{out}/{p}/summary.json"))
    c = tomllib.load(open(f"{out}/{p}/config.toml", "rb"))
    print(f"| {c['name']} | {len(s['final_eval_reward'])} | {c['iterations']} | "
          f"{s['final_eval_reward_mean']:.3f} ± {s['final_eval_reward_std']:.3f} | {s['wall_s']:.0f} s |")
PY
cat "$out/results.md"
