#!/usr/bin/env bash
# Reproduces docs/results.md.
#   bash docs/results/reproduce.sh converged        (the four agents with the opt-in start curriculum, seed 0,
#                                                     each until 1.5x on all 20 goals or 58 minutes, then the report;
#                                                     68 minutes with JOBS=2 on 2026-12-18, then the report:
#                                                     16 minutes for three checkpoints on one core)
# The earlier 500,000-frame budget without learning (docs/results/budget-500k/): zhu, usf, sfdp and vusfa
# with deploy/configs/thesis-reproduction.toml and 3 seeds each, then every run evaluated.
#   bash docs/results/reproduce.sh [train|evaluate|all]     (JOBS=2 runs at a time, one per core)
#   bash docs/results/reproduce.sh longer                   (zhu seed 0 continued to 3,000,000 frames)
# Runs that finished (summary.json present) and evaluations already in place are skipped, so an
# interrupted reproduction continues where it stopped.
set -euo pipefail
cd "$(dirname "$0")/../.."
STAGE=${1:-all}
JOBS=${JOBS:-2}
SCENES=${SCENES:-scenes/thesis}
RUNS=${RUNS:-runs/thesis}
OUT=${OUT:-runs/thesis-report}
AGENTS=(vusfa sfdp usf zhu)   # slowest first, so the two lanes end together
SEEDS=(0 1 2)
export OMP_NUM_THREADS=1

[ -d "$SCENES" ] || usfnav scenes build --preset thesis --out "$SCENES"
mkdir -p "$RUNS"

if [ "$STAGE" = train ] || [ "$STAGE" = all ]; then
  for seed in "${SEEDS[@]}"; do for agent in "${AGENTS[@]}"; do echo "$agent $seed"; done; done |
    xargs -P "$JOBS" -L 1 sh -c 'run="$0/$2-seed$3"; [ -f "$run/summary.json" ] ||
      { usfnav train --agent "$2" --scenes "$1" --config deploy/configs/thesis-reproduction.toml --set seed="$3" \
        --out "$run" > "$run.log" 2>&1 && echo "trained $2 seed $3"; }' "$RUNS" "$SCENES"
fi

if [ "$STAGE" = evaluate ] || [ "$STAGE" = all ]; then
  checkpoints=()
  for agent in zhu usf sfdp vusfa; do for seed in "${SEEDS[@]}"; do checkpoints+=("$RUNS/$agent-seed$seed/checkpoint.pt"); done; done
  # zero-shot: 100 sampled goal states per scene plus the 20 training goals, 10 starts each, 500-step cap,
  # sampled actions; fine-tuning: each agent's seed-0 run, 5 trials x 4 distances x 30,000 frames
  usfnav report "${checkpoints[@]}" --scenes "$SCENES" --out "$OUT" --goals-per-scene 100 \
    --finetune-frames 30000 --finetune-per-agent 1 --jobs "$JOBS"
  cp "$OUT/report.md" "$OUT/zero_shot.png" "$OUT/finetune.png" docs/results/budget-500k/
fi

if [ "$STAGE" = converged ]; then
  # time to learn with deploy/configs/start-curriculum.toml's settings: zhu as first measured (128 envs, lr
  # annealed over 20 M frames), the others as rerun after the faster learning step (256 envs, 30 M frames)
  mkdir -p runs/ttl
  printf '%s\n' "vusfa -256 256 30000000" "sfdp -256 256 30000000" "usf -256 256 30000000" "zhu '' 128 20000000" |
    xargs -P "$JOBS" -L 1 sh -c 'out="runs/ttl/thesis-$1-curriculum$2"; [ -f "$out/time_to_learn.json" ] ||
      python bench/time_to_learn.py --scenes "$0" --agent "$1" --minutes 58 --set standardize_inputs=true \
        --set start_curriculum=true --set lr=0.002 --set envs_per_worker="$3" --set frames="$4" \
        --set lr_anneal_frames="$4" --set dashboard=false --set status_seconds=60 --out "$out" > "$out.log" 2>&1' "$SCENES"
  usfnav report runs/ttl/thesis-zhu-curriculum/checkpoint.pt runs/ttl/thesis-{usf,sfdp,vusfa}-curriculum-256/checkpoint.pt --scenes "$SCENES" \
    --out runs/thesis-curriculum-report --goals-per-scene 100 --finetune-frames 30000 --finetune-per-agent 1 --jobs "$JOBS"
  cp runs/thesis-curriculum-report/{report.md,zero_shot.png,finetune.png} docs/results/
fi

if [ "$STAGE" = longer ]; then
  # a longer budget for one run: zhu seed 0 continued from 500,000 to 3,000,000 frames, same settings
  mkdir -p runs/thesis-long
  [ -d runs/thesis-long/zhu-seed0 ] || cp -r "$RUNS/zhu-seed0" runs/thesis-long/zhu-seed0
  usfnav train --agent zhu --scenes "$SCENES" --out runs/thesis-long/zhu-seed0 --resume --frames 3000000 > runs/thesis-long/zhu-seed0.log 2>&1
  usfnav report runs/thesis-long/zhu-seed0/checkpoint.pt --scenes "$SCENES" --out runs/thesis-long-report --goals-per-scene 100 --finetune-frames 0
  mkdir -p docs/results/budget-500k/longer-zhu && cp runs/thesis-long-report/report.md runs/thesis-long-report/zero_shot.png docs/results/budget-500k/longer-zhu/
fi
