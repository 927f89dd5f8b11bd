#!/usr/bin/env bash
# Reproduces docs/results.md.
#   bash docs/results/reproduce.sh [STAGE] [OUT]
# STAGE:
#   headline (default)  the headline tables: zhu, usf, sfdp and vusfa with the opt-in start curriculum, seed 0,
#                       each until 1.5x on all 20 goals or 58 minutes, then the report over the four checkpoints
#                       (68 minutes of training with JOBS=2 on 2026-12-18, then 16 minutes of report for three
#                       checkpoints on one core). "converged" is the same stage.
#   budget-500k         the earlier 500,000-frame budget without the curriculum (docs/results/budget-500k/):
#                       the four agents with deploy/configs/thesis-reproduction.toml, 3 seeds each, then the report
#   longer              budget-500k's zhu seed 0 continued to 3,000,000 frames (give the OUT of budget-500k)
#   heldout             the held-out-goal report: sfdp, usf and zhu with deploy/configs/generalise.toml, 3 seeds each,
#                       4,000,000 frames, then the report on the held-out split and on the thesis's split
#   seeds               the thesis-preset table with 3 seeds: zhu, usf, sfdp and vusfa with usfnav train's defaults,
#                       3 seeds each, each until 1.5x on all 20 goals or 16,000,000 frames and then evaluated (the
#                       thesis's protocols, fine-tuning from every checkpoint and from scratch once per agent), then the
#                       report over all 12 from the results kept in OUT/seeds; run again with the same OUT, it goes on
#                       with the runs whose results are not there yet (LABELS="zhu-seed1 zhu-seed2" runs only those)
# OUT: the folder for the runs, the reports and the figures; by default a new one, results-DATE-TIME. The
# committed figures are only replaced when OUT is docs/results: the figures then go there and the runs to
# runs/ (RUNS=... names another folder).
# JOBS=2 runs at a time, one thread each. Runs that finished and evaluations already in place are skipped, so
# an interrupted reproduction continues where it stopped when given the same OUT.
set -euo pipefail
cd "$(dirname "$0")/../.."
STAGE=${1:-headline}
OUT=${2:-results-$(date +%Y%m%d-%H%M%S)}
JOBS=${JOBS:-2}
SCENES=${SCENES:-scenes/thesis}
if [ "$(realpath -m "$OUT")" = "$(realpath -m docs/results)" ]; then
  FIGURES=docs/results
  RUNS=${RUNS:-runs}
else
  FIGURES=$OUT
  RUNS=${RUNS:-$OUT/runs}
fi
AGENTS=(vusfa sfdp usf zhu)   # slowest first, so the two lanes end together
SEEDS=(0 1 2)
export OMP_NUM_THREADS=1

case "$STAGE" in
  headline | converged | budget-500k | longer | heldout | seeds) ;;
  *) echo "reproduce.sh: unknown stage $STAGE (headline, budget-500k, longer, heldout or seeds)" >&2; exit 2 ;;
esac
[ -d "$SCENES" ] || usfnav scenes build --preset thesis --out "$SCENES"
mkdir -p "$RUNS" "$FIGURES"
echo "runs in $RUNS, figures in $FIGURES"

if [ "$STAGE" = headline ] || [ "$STAGE" = converged ]; then
  # the settings of the headline runs: deploy/configs/start-curriculum.toml's (start curriculum, standardized
  # inputs, lr 0.002), the time-limit cut as a terminal as when they ran, and per agent the batch and the
  # frames over which lr anneals: zhu 128 envs and 20 M frames, the others 256 envs and 30 M frames
  mkdir -p "$RUNS/ttl" "$FIGURES/time-to-learn"
  printf '%s\n' "vusfa -256 256 30000000" "sfdp -256 256 30000000" "usf -256 256 30000000" "zhu '' 128 20000000" |
    xargs -P "$JOBS" -L 1 sh -c 'out="$1/ttl/thesis-$2-curriculum$3"; [ -f "$out/time_to_learn.json" ] ||
      python3 bench/time_to_learn.py --scenes "$0" --agent "$2" --minutes 58 --set standardize_inputs=true \
        --set start_curriculum=true --set lr=0.002 --set time_limit_terminal=true --set envs_per_worker="$4" \
        --set frames="$5" --set lr_anneal_frames="$5" --set dashboard=false --set status_seconds=60 \
        --out "$out" > "$out.log" 2>&1' "$SCENES" "$RUNS"
  for run in "$RUNS"/ttl/thesis-*-curriculum*/; do
    cp "$run/time_to_learn.png" "$FIGURES/time-to-learn/$(basename "$run").png"
  done
  # zero-shot: 100 sampled goal states per scene plus the 20 training goals, 10 starts each, 500-step cap,
  # sampled actions; fine-tuning: 5 trials x 4 distances x 30,000 frames
  usfnav report "$RUNS/ttl/thesis-zhu-curriculum/checkpoint.pt" "$RUNS"/ttl/thesis-{usf,sfdp,vusfa}-curriculum-256/checkpoint.pt \
    --scenes "$SCENES" --out "$RUNS/thesis-curriculum-report" --goals-per-scene 100 --finetune-frames 30000 \
    --finetune-per-agent 1 --jobs "$JOBS"
  cp "$RUNS"/thesis-curriculum-report/{report.md,zero_shot.png,finetune.png} "$FIGURES/"
fi

if [ "$STAGE" = budget-500k ]; then
  mkdir -p "$RUNS/thesis"
  for seed in "${SEEDS[@]}"; do for agent in "${AGENTS[@]}"; do echo "$agent $seed"; done; done |
    xargs -P "$JOBS" -L 1 sh -c 'run="$0/thesis/$2-seed$3"; [ -f "$run/summary.json" ] ||
      { usfnav train --agent "$2" --scenes "$1" --config deploy/configs/thesis-reproduction.toml --set seed="$3" \
        --out "$run" > "$run.log" 2>&1 && echo "trained $2 seed $3"; }' "$RUNS" "$SCENES"
  checkpoints=()
  for agent in zhu usf sfdp vusfa; do for seed in "${SEEDS[@]}"; do checkpoints+=("$RUNS/thesis/$agent-seed$seed/checkpoint.pt"); done; done
  # the same protocols as the headline report; fine-tuning on each agent's seed-0 run
  usfnav report "${checkpoints[@]}" --scenes "$SCENES" --out "$RUNS/thesis-report" --goals-per-scene 100 \
    --finetune-frames 30000 --finetune-per-agent 1 --jobs "$JOBS"
  mkdir -p "$FIGURES/budget-500k"
  cp "$RUNS"/thesis-report/{report.md,zero_shot.png,finetune.png} "$FIGURES/budget-500k/"
fi

if [ "$STAGE" = longer ]; then
  # a longer budget for one run of budget-500k: zhu seed 0 continued from 500,000 to 3,000,000 frames
  [ -f "$RUNS/thesis/zhu-seed0/checkpoint.pt" ] || { echo "reproduce.sh: run budget-500k into $OUT first" >&2; exit 2; }
  mkdir -p "$RUNS/thesis-long"
  [ -d "$RUNS/thesis-long/zhu-seed0" ] || cp -r "$RUNS/thesis/zhu-seed0" "$RUNS/thesis-long/zhu-seed0"
  usfnav train --agent zhu --scenes "$SCENES" --out "$RUNS/thesis-long/zhu-seed0" --resume --frames 3000000 \
    > "$RUNS/thesis-long/zhu-seed0.log" 2>&1
  usfnav report "$RUNS/thesis-long/zhu-seed0/checkpoint.pt" --scenes "$SCENES" --out "$RUNS/thesis-long-report" \
    --goals-per-scene 100 --finetune-frames 0
  mkdir -p "$FIGURES/budget-500k/longer-zhu"
  cp "$RUNS"/thesis-long-report/{report.md,zero_shot.png} "$FIGURES/budget-500k/longer-zhu/"
fi

if [ "$STAGE" = heldout ]; then
  # the recipe for unseen goals (docs/agents.md, "Generalising to unseen goals") with a frame budget, so that
  # runs sharing the machine train as far; lr anneals over the defaults' 30 M frames, as in a 30-minute run
  mkdir -p "$RUNS/heldout"
  for seed in "${SEEDS[@]}"; do for agent in sfdp usf zhu; do echo "$agent $seed"; done; done |
    xargs -P "$JOBS" -L 1 sh -c 'run="$0/heldout/$2-seed$3"; [ -f "$run/summary.json" ] ||
      { usfnav train --agent "$2" --scenes "$1" --config deploy/configs/generalise.toml --frames 4000000 \
        --set lr_anneal_frames=30000000 --set seed="$3" --out "$run" > "$run.log" 2>&1 && echo "trained $2 seed $3"; }' \
      "$RUNS" "$SCENES"
  checkpoints=()
  for agent in sfdp usf zhu; do for seed in "${SEEDS[@]}"; do checkpoints+=("$RUNS/heldout/$agent-seed$seed/checkpoint.pt"); done; done
  # 50 held-out (or, on the thesis's split, sampled) goal states per scene and 50 of each scene's training
  # goals, 10 starts each, 500-step cap, sampled actions; the random walk on the same episodes
  for split in heldout thesis; do
    usfnav report "${checkpoints[@]}" --scenes "$SCENES" --out "$RUNS/heldout-report-$split" --split "$split" \
      --goals-per-scene 50 --finetune-frames 0 --jobs "$JOBS"
    mkdir -p "$FIGURES/heldout/$split-split"
    cp "$RUNS/heldout-report-$split"/{report.md,zero_shot.png} "$FIGURES/heldout/$split-split/"
  done
fi

if [ "$STAGE" = seeds ]; then
  # usfnav train's defaults (the start curriculum, 256 envs, lr 0.002 annealed over 30 M frames) with a frame
  # budget rather than a wall-clock one, so that runs sharing the machine train as far; a run that was
  # interrupted continues from its last checkpoint. Each run is evaluated as soon as it has trained, into the
  # report's folder, which keeps its results and what it read of the run: a reproduction spread over several
  # machines, whose runs folder is lost in between, goes on from what that folder holds.
  # Zero-shot as the headline report; fine-tuning from every checkpoint, 2 trials x 4 distances x 300,000
  # frames, and the same trials from scratch once per agent (on its seed-0 run).
  REPORT="$FIGURES/seeds"
  mkdir -p "$RUNS/seeds" "$REPORT"
  export RUNS SCENES REPORT
  evaluated() {  # whether the report's folder holds every result of run $1 (seed $2)
    local label=$1 protocols=(finetune)
    [ "$2" = 0 ] && protocols+=(finetune-scratch)
    [ -f "$REPORT/$label/zero-shot/settings.json" ] && [ -f "$REPORT/$label/zero-shot/summary.json" ] || return 1
    for protocol in "${protocols[@]}"; do
      [ -f "$REPORT/$label/$protocol/settings.json" ] && [ -f "$REPORT/$label/$protocol/curves.csv.gz" ] || return 1
    done
  }
  evaluate_run() {
    local agent=$1 seed=$2 label="$1-seed$2" run="$RUNS/seeds/$1-seed$2" scratch=""
    [ "$seed" = 0 ] && scratch=--finetune-from-scratch
    evaluated "$label" "$seed" && return 0
    if [ ! -f "$run/summary.json" ]; then
      local resume=""
      [ -f "$run/checkpoint.pt" ] && resume=--resume
      usfnav train --agent "$agent" --scenes "$SCENES" --set seed="$seed" --set target_ratio=1.5 --frames 16000000 \
        --set status_seconds=60 --out "$run" $resume >> "$run.log" 2>&1 || { echo "$label: training failed, see $run.log"; return 1; }
      echo "trained $label"
    fi
    usfnav report "$run/checkpoint.pt" --scenes "$SCENES" --out "$REPORT" --goals-per-scene 100 \
      --finetune-frames 300000 --trials 2 $scratch >> "$run-report.log" 2>&1 ||
      { echo "$label: evaluation failed, see $run-report.log"; return 1; }
    echo "evaluated $label"
  }
  export -f evaluated evaluate_run
  # LABELS="zhu-seed1 zhu-seed2" runs only those, so that machines can share the stage (each then commits or
  # copies back OUT/seeds)
  if [ -n "${LABELS:-}" ]; then
    for label in $LABELS; do echo "${label%-seed*} ${label##*-seed}"; done
  else
    for seed in "${SEEDS[@]}"; do for agent in "${AGENTS[@]}"; do echo "$agent $seed"; done; done
  fi | xargs -P "$JOBS" -L 1 bash -c 'evaluate_run "$@"' _ || echo "some runs failed (above); the others went on"
  checkpoints=() missing=()
  for agent in zhu usf sfdp vusfa; do for seed in "${SEEDS[@]}"; do
    checkpoints+=("$RUNS/seeds/$agent-seed$seed/checkpoint.pt")
    evaluated "$agent-seed$seed" "$seed" || missing+=("$agent-seed$seed")
  done; done
  if [ "${#missing[@]}" -gt 0 ]; then
    echo "the report over all 12 waits for: ${missing[*]}"
  else
    # the report over all 12, from the results in its folder
    usfnav report "${checkpoints[@]}" --scenes "$SCENES" --out "$REPORT" --goals-per-scene 100 \
      --finetune-frames 300000 --trials 2 --finetune-from-scratch --jobs "$JOBS"
  fi
fi
