#!/usr/bin/env bash
# Evaluator v2 (issue 13): every model on data v2 with the same budget rules, checkpoints chosen by
# the cell, then Table III (v2 val and v1 val) and the robustness map. Every step resumes: rerun
# the same command after an interruption (trainers continue from last.pt, selection and replay
# reuse the episode logs they already have).
#
#   model/weights/train_v2.sh [STEP...]      STEP: freeze train select table map cell   (default: all)
#   model/weights/train_v2.sh train MODEL...      train those runs only, one after the other
#   model/weights/train_v2.sh persist [MODEL...]   copy the runs' resumable state into PERSIST (tracked)
#   model/weights/train_v2.sh restore [MODEL...]   the reverse, for runs missing from RUNS (train does it too)
#   model/weights/train_v2.sh c_eval              early fusion (c)'s reduced evaluation (RESULTS O): val-loss pick,
#                                                  Table III, isolated test + household cells (resumable;
#                                                  persist keeps them)
#   model/weights/train_v2.sh select_x            RESULTS X plan part 4: the shipped weights and the from-scratch
#                                                  pair's checkpoints, one rest selection ranked by pick score
#   model/weights/train_v2.sh select_y            RESULTS Y: the shipped weights, equigqnet_k64c (continued) and
#                                                  equigqnet_k64op (continued with the shipped weights' own
#                                                  labelled picks), ranked by pick score
#   model/weights/train_v2.sh keep [MINUTES]       loop: persist every run and commit PERSIST and the verified
#                                                  TRAIN folder by path (never -a), every MINUTES (60), while
#                                                  the diffs since KEEP_BASE stay under KEEP_MAX_MIB (120);
#                                                  keep 0: once, now
#
# runs/ is not tracked, and a fresh clone (a new session, another machine) starts without it: the
# training state lives on in PERSIST (model/weights/v2_progress/<model>/: last.pt, candidates/,
# metrics.jsonl, log.jsonl) and the frozen data snapshot's manifest (PERSIST/data_train.manifest.json,
# whose shards are tracked in TRAIN). `freeze` rebuilds the same snapshot from it and `train`
# restores each run from it before resuming, so a run continues bit-exactly on any clone.
#
# Budget rules (issue 13; MODEL_CARD.md "Evaluator v2"): BUDGET grasp samples (10x the 135,855 of
# the v1 runs) unless validation loss plateaus first (PATIENCE validations without gain, one every
# VAL_EVERY grasps); one torch thread per run, two runs side by side on the 2-core machine.
# Two models cannot reach BUDGET inside the ~8 h of one core the issue allows, so they get what
# fits 8 h at their measured training rates (1 thread, 512 points, this CPU; MODEL_CARD.md):
# early fusion (c) -> BUDGET_C, published PointNetGPD 29 grasps/s -> BUDGET_PUB (and STOP_PUB below).
# (c): 7.8 grasps/s on the 2-core AVX2-only AMD EPYC it trains on (2026-12-22, the other core busy),
# so 8 h give ~225k; the 460k first planned assumed 16.7 grasps/s on a faster EPYC with native bf16
# (EquiGQNet 106 grasps/s: 3.6 h for BUDGET; light PointNetGPD ~540, late fusion ~1,800).
set -euo pipefail
cd "$(dirname "$0")/../.."
TRAIN=${TRAIN:-data/v2/train} VAL=${VAL:-data/v2/val} VAL_V1=${VAL_V1:-data/val} RUNS=${RUNS:-runs/v2}
NPTS=${NPTS:-512}            # EquiGQNet / (c) / light / late fusion crop size: MODEL_CARD.md "Points per crop"
BUDGET=${BUDGET:-1358550} BUDGET_C=${BUDGET_C:-230000} BUDGET_PUB=${BUDGET_PUB:-800000}
VAL_EVERY=${VAL_EVERY:-100000} PATIENCE=${PATIENCE:-4}
# torch threads per run: 1 (the budget rules' measuring condition); THREADS=2 lets a run that has the
# machine to itself use both cores. Same batches, order and schedule; only float reduction order
# differs, so a run resumed with another count continues statistically, not bit-exactly.
THREADS=${THREADS:-1}
PERSIST=${PERSIST:-model/weights/v2_progress}
PY=${PY:-.venv/bin/python} EQ=${EQ:-.venv/bin/equigq}
MODELS=(equigqnet pointnetgpd_published pointnetgpd_light graspgen early_fusion_c equigqnet_long equigqnet_full
        equigqnet_k64 equigqnet_k128 equigqnet_k64b equigqnet_k64c equigqnet_k64v3a equigqnet_k64r equigqnet_k64w equigqnet_k64d equigqnet_s64 equigqnet_s64rich equigqnet_k64op equigqnet_k64h equigqnet_k64p equigqnet_s64p equigqnet_s64rich_long)
declare -A LABEL=([equigqnet]=equigqnet [pointnetgpd_published]=pointnetgpd_published
                  [pointnetgpd_light]=pointnetgpd_light [graspgen]=late_fusion [early_fusion_c]=early_fusion_c
                  [equigqnet_long]=equigqnet [equigqnet_full]=equigqnet [equigqnet_k64]=equigqnet
                  [equigqnet_k128]=equigqnet [equigqnet_k64b]=equigqnet [equigqnet_k64c]=equigqnet
                  [equigqnet_k64v3a]=equigqnet [equigqnet_k64r]=equigqnet [equigqnet_k64w]=equigqnet [equigqnet_k64d]=equigqnet [equigqnet_s64]=equigqnet [equigqnet_s64rich]=equigqnet [equigqnet_k64op]=equigqnet [equigqnet_k64h]=equigqnet [equigqnet_k64p]=equigqnet [equigqnet_s64p]=equigqnet [equigqnet_s64rich_long]=equigqnet)
# equigqnet_long: the v2 EquiGQNet run continued (its validation loss was still falling at the end
# of BUDGET): the paper's schedule restarted from its final checkpoint for another BUDGET samples,
# seed 1 (new batch order and augmentation), same data; 2 x BUDGET in all, within the ~8 h cap.
# equigqnet_full: the shipped weights (equigqnet_long's 500k checkpoint, which saw the 145-scene
# snapshot) continued on the complete data v2 (410 scenes, 200k grasps: 2.9x the grasps, 2.8x the
# household ones) with the same restarted schedule, seed 2, for BUDGET_FULL samples (2.5 passes).
BUDGET_FULL=${BUDGET_FULL:-500000}
# equigqnet_k64 / _k128 (issue 17's per-grasp cost lever): the shipped weights fine-tuned with MAF
# pooling over the K crop points nearest each grasp's closing region (ModelConfig.pool_k; the
# projection, 97 % of the per-grasp FLOPs, runs on K points instead of 512), on the complete data
# v2, same restarted schedule, seed 3, BUDGET_LOCAL samples. equigqnet_k64b: equigqnet_k64 continued
# (its validation AUROC still rose at its end) for another BUDGET_LOCAL, restarted schedule, seed 4.
# equigqnet_k64c: equigqnet_k64b (shipped 2026-12-20) continued the same way, seed 5: its validation
# loss still fell (0.650 -> 0.627 over its 300k). equigqnet_k64v3a: the shipped equigqnet_k64b
# continued the same way (seed 6) on V3A, data v2 with the cell's collision label (`equigq data
# relabel data/v2/train data/v3a/train`: grasps the straight approach does not reach are collisions;
# clients/replay/RESULTS.md S). equigqnet_k64r: the shipped equigqnet_k64b continued the same way
# (seed 7) on V2R, data v2 with every scene at rest (`equigq data resettle data/v2/train
# data/v2r/train`: scenes that moved > 0.5 mm in 0.25 s generated again with settle rest; RESULTS V).
# equigqnet_k64w: _k64c's recipe (the shipped equigqnet_k64b, seed 5, BUDGET_LOCAL) with the retained
# vector channels widened 1 -> 4 per level (--equiv-widths 4,4,4,4; model/widen.py keeps the
# shipped function at step 0): EquiGQNet underfits the collision-free ranking (RESULTS X).
# equigqnet_k64d: the same recipe with a residual point-wise layer after MixConv instead (--point-hidden
# 128, its output layer at zero: the shipped function at step 0; RESULTS X, plan part 2).
# equigqnet_s64 / _s64rich: from scratch on the complete data v2, BUDGET samples, seed 8, K = 64: the
# shipped architecture, and the same with a richer per-point path (4 retained channels per level and
# the point-wise layer), to see whether capacity a fine-tune cannot reach helps when trained in from
# the start (RESULTS X, plan part 3). Several sessions of one core each; they resume from last.pt.
# equigqnet_k64op: _k64c's recipe (the shipped weights, _k64b's end, continued: seed 5, BUDGET_LOCAL, data
# v2 train) plus the shipped weights' own CEM picks on fresh train scenes, labelled (OP, equigq data
# onpolicy), each shown OP_REPEAT times per epoch (RESULTS Y): _k64c is its control.
# equigqnet_k64h: _k64c's recipe with MAF's K = 64 points chosen over the hand's box instead of a ball
# around the closing-region centre (--pool-metric hand; RESULTS Z: EquiGQNet's ranked picks collide
# twice as often as the light model's in household clutter): _k64c is its control.
# equigqnet_k64p: _k64c's recipe with MAF also reading each pooled point's grasp-frame coordinates
# (--point-local, started at zero from the shipped weights; RESULTS AA: the light model, which
# reads exactly those, ranks one object's collision-free grasps 6 pp better): _k64c is its control.
# equigqnet_s64p: _s64's recipe (from scratch, seed 8, K = 64, BUDGET) with --point-local: AA found the
# continued network barely uses the coordinates; trained with them from the start (RESULTS AB).
# _s64 is its control. ~2.5 h of one core, over sessions; resumes from last.pt.
# equigqnet_s64rich_long: _s64rich's end continued with the restarted schedule (seed 9) for
# BUDGET_RICHLONG samples, so that the widened from-scratch network has seen as many grasp samples
# as the shipped weights' lineage (1,358,550 + 500k + 300k + 300k = 2.46M; RESULTS AD).
BUDGET_RICHLONG=${BUDGET_RICHLONG:-1100000}
OP=${OP:-data/v2/onpolicy-8d4b} OP_REPEAT=${OP_REPEAT:-4}
V3A=${V3A:-data/v3a/train} V2R=${V2R:-data/v2r/train}
BUDGET_LOCAL=${BUDGET_LOCAL:-300000}
# The published PointNetGPD hit the ~8 h cap first: 14-15 grasps/s alone on a core of the 2-core
# AVX2-only EPYC (not the 29 planned) put 8 h at ~400-430k samples, and at 376k its train_seconds
# (wall time on one thread) read 9.5 h. So it stops at STOP_PUB, its next validation point, with
# the lr schedule of the BUDGET_PUB plan unchanged (--lr-decay-every pinned to that plan's
# epochs / 25, so the resumed run is the same run, truncated).
STOP_PUB=${STOP_PUB:-400000}
declare -A CONFIG=([equigqnet_long]=equigqnet [equigqnet_full]=equigqnet [equigqnet_k64]=equigqnet
                   [equigqnet_k128]=equigqnet [equigqnet_k64b]=equigqnet [equigqnet_k64c]=equigqnet
                   [equigqnet_k64v3a]=equigqnet [equigqnet_k64r]=equigqnet [equigqnet_k64w]=equigqnet [equigqnet_k64d]=equigqnet [equigqnet_s64]=equigqnet [equigqnet_s64rich]=equigqnet [equigqnet_k64op]=equigqnet [equigqnet_k64h]=equigqnet [equigqnet_k64p]=equigqnet [equigqnet_s64p]=equigqnet [equigqnet_s64rich_long]=equigqnet)
declare -A EXTRA=([equigqnet_long]="--init $RUNS/equigqnet/final.pt --seed 1"
                  [equigqnet_full]="--init $PERSIST/equigqnet_long/candidates/step-0002497.pt --seed 2"  # = equigqnet.pt 3d53c10d4ba8, pinned
                  [equigqnet_k64]="--init $PERSIST/equigqnet_long/candidates/step-0002497.pt --seed 3 --pool-k 64"
                  [equigqnet_k128]="--init $PERSIST/equigqnet_long/candidates/step-0002497.pt --seed 3 --pool-k 128"
                  [equigqnet_k64b]="--init $PERSIST/equigqnet_k64/final.pt --seed 4 --pool-k 64"  # = 0729e27787a5
                  [equigqnet_k64c]="--init $PERSIST/equigqnet_k64b/final.pt --seed 5 --pool-k 64"  # = 8d4b01763030, shipped
                  [equigqnet_k64v3a]="--init $PERSIST/equigqnet_k64b/final.pt --seed 6 --pool-k 64"
                  [equigqnet_k64r]="--init $PERSIST/equigqnet_k64b/final.pt --seed 7 --pool-k 64"
                  [equigqnet_k64w]="--init $PERSIST/equigqnet_k64b/final.pt --seed 5 --pool-k 64 --equiv-widths 4,4,4,4"
                  [equigqnet_k64d]="--init $PERSIST/equigqnet_k64b/final.pt --seed 5 --pool-k 64 --point-hidden 128"
                  [equigqnet_s64]="--seed 8 --pool-k 64"
                  [equigqnet_s64rich]="--seed 8 --pool-k 64 --equiv-widths 4,4,4,4 --point-hidden 128"
                  [equigqnet_k64op]="--init $PERSIST/equigqnet_k64b/final.pt --seed 5 --pool-k 64 --repeat 1 --data $OP --repeat $OP_REPEAT"
                  [equigqnet_k64h]="--init $PERSIST/equigqnet_k64b/final.pt --seed 5 --pool-k 64 --pool-metric hand"
                  [equigqnet_k64p]="--init $PERSIST/equigqnet_k64b/final.pt --seed 5 --pool-k 64 --point-local"
                  [equigqnet_s64p]="--seed 8 --pool-k 64 --point-local"
                  [equigqnet_s64rich_long]="--init $PERSIST/equigqnet_s64rich/final.pt --seed 9 --pool-k 64 --equiv-widths 4,4,4,4 --point-hidden 128")
declare -A DATA=([equigqnet_full]=$TRAIN [equigqnet_k64]=$TRAIN [equigqnet_k128]=$TRAIN [equigqnet_k64b]=$TRAIN [equigqnet_k64c]=$TRAIN [equigqnet_k64v3a]=$V3A [equigqnet_k64r]=$V2R [equigqnet_k64w]=$TRAIN [equigqnet_k64d]=$TRAIN [equigqnet_s64]=$TRAIN [equigqnet_s64rich]=$TRAIN [equigqnet_k64op]=$TRAIN [equigqnet_k64h]=$TRAIN [equigqnet_k64p]=$TRAIN [equigqnet_s64p]=$TRAIN [equigqnet_s64rich_long]=$TRAIN)  # the others: the frozen snapshot RUNS/data/train
STEPS=("$@"); [ ${#STEPS[@]} -eq 0 ] && STEPS=(freeze train select table map cell)
want() { local s; for s in "${STEPS[@]}"; do [ "$s" = "$1" ] && return 0; done; return 1; }
mkdir -p "$RUNS"

freeze() {  # freeze SRC DST: manifest first, then the shards it lists (a growing folder stays consistent)
  mkdir -p "$2"
  [ -f "$2/manifest.json" ] && return 0
  if [ -f "$PERSIST/data_train.manifest.json" ]; then  # the snapshot the persisted runs trained on
    cp "$PERSIST/data_train.manifest.json" "$2/manifest.json"
  else
    cp "$1/manifest.json" "$2/manifest.json"
    cp "$2/manifest.json" "$PERSIST/data_train.manifest.json"
  fi
  $PY -c "import json,sys; print('\n'.join(e['file'] for e in json.load(open(sys.argv[1]))['shards'].values()))" \
    "$2/manifest.json" | while read -r f; do cp "$1/$f" "$2/$f"; done
  $EQ data verify "$2"
}

restore() {  # restore MODEL: a fresh clone has no runs/; continue from the persisted state
  local m=$1
  [ -f "$RUNS/$m/last.pt" ] || [ ! -f "$PERSIST/$m/last.pt" ] || {
    mkdir -p "$RUNS/$m"; cp -r "$PERSIST/$m/." "$RUNS/$m/"; echo "restored $m from $PERSIST/$m"; }
}

persist() {  # persist MODEL: what a fresh clone needs to resume it (weights-only candidates included)
  local m=$1
  [ -f "$RUNS/$m/last.pt" ] || return 0
  mkdir -p "$PERSIST/$m/candidates"
  cp "$RUNS/$m/last.pt" "$PERSIST/$m/last.pt.tmp" && mv "$PERSIST/$m/last.pt.tmp" "$PERSIST/$m/last.pt"
  # the last two: c_eval's Table III, so that c_eval on a fresh clone does not evaluate again
  for f in metrics.jsonl log.jsonl final.pt table3_v2val.json table3_v1val.json; do [ -f "$RUNS/$m/$f" ] && cp "$RUNS/$m/$f" "$PERSIST/$m/$f"; done
  [ -d "$RUNS/$m/candidates" ] && cp -n "$RUNS/$m/candidates/"*.pt "$PERSIST/$m/candidates/" 2>/dev/null || true
  # the cell's episode logs of selection (~4 MB), so that `select` on a fresh clone replays nothing
  local e
  for e in "$RUNS/$m/selection/"*; do  # not the servers' logs
    [ -e "$e" ] && [ "${e##*/}" != server-logs ] && mkdir -p "$PERSIST/$m/selection" && cp -ru "$e" "$PERSIST/$m/selection/"
  done
  rm -rf "$PERSIST/$m/selection/"*/server-logs  # a round played on its own (--out RUN/selection/final-seedN) logs there too
  if [ -d "$RUNS/$m/cell" ]; then  # c_eval's cell episodes (no clouds, ~2 KB each): a cell that spans sessions
    mkdir -p "$PERSIST/$m/cell" && cp -ru "$RUNS/$m/cell/." "$PERSIST/$m/cell/"
    find "$PERSIST/$m/cell" -name server-logs -type d -prune -exec rm -rf {} +
  fi
  return 0
}

train() {  # train MODEL BUDGET [extra args]
  local m=$1 b=$2; shift 2
  restore "$m"
  [ "$m" = equigqnet_long ] && restore equigqnet  # its --init
  local npts=(--n-points "$NPTS")
  [ "$m" = pointnetgpd_published ] && npts=()  # its config's 2,048 crop points (model/config.py)
  local extra=(--seed 0); [ -n "${EXTRA[$m]:-}" ] && read -r -a extra <<< "${EXTRA[$m]}"
  if [ "$m" = pointnetgpd_published ]; then  # the 8 h cap above: BUDGET_PUB's schedule, stopped at STOP_PUB
    local n; n=$($PY -c "import json,sys; print(sum(e['n_grasps'] for e in json.load(open(sys.argv[1]))['shards'].values()))" \
      "$RUNS/data/train/manifest.json")
    extra+=(--lr-decay-every "$($PY -c "print(repr($BUDGET_PUB / $n / 25))")"); b=$STOP_PUB
  fi
  nice -n 10 $EQ train --config "${CONFIG[$m]:-$m}" --data "${DATA[$m]:-$RUNS/data/train}" --val "$VAL" "${npts[@]}" \
    --budget-grasps "$b" --val-every-grasps "$VAL_EVERY" --patience "$PATIENCE" \
    --threads "$THREADS" "${extra[@]}" --no-progress --out "$RUNS/$m" "$@" >> "$RUNS/$m.log" 2>&1
}

select_one() {  # select MODEL: the cell picks among its candidates (logs reused, so cheap to rerun)
  nice -n 10 $EQ replay select "$RUNS/$1" --out "$RUNS/$1/selection" | tee "$RUNS/$1.select.txt"
}

keep_once() {  # persist every run, then commit PERSIST (and TRAIN when verified) unless over the size rule
  local m c spent=0 next paths=("$PERSIST")
  for m in "${MODELS[@]}"; do persist "$m"; done
  $EQ data verify "$TRAIN" >/dev/null 2>&1 && paths+=("$TRAIN")  # a shard half-written is not committed
  git add "${paths[@]}"
  for c in $(git rev-list "$base..HEAD"); do spent=$(( spent + $(git show --binary --format= "$c" | wc -c) )); done
  next=$(git diff --cached --binary -- "${paths[@]}" | wc -c)
  if [ $(( spent + next )) -gt "$max" ]; then
    echo "$(date -u) not committed: $(( (spent + next) >> 20 )) MiB of diffs since $base would pass KEEP_MAX_MIB"
    git reset -q -- "${paths[@]}"; return 0
  fi
  git commit -q -m "v2 progress: run states persisted; $TRAIN verified" -- "${paths[@]}" && \
    echo "$(date -u) committed ${paths[*]} ($(( next >> 20 )) MiB; $(( (spent + next) >> 20 )) MiB since $base)"
  return 0
}

if [ "${STEPS[0]}" = keep ]; then  # keep [MINUTES]: the session's safety net while runs go on
  # A session may submit at most 256 MiB of diffs, all its commits added up. A changed binary file's
  # diff carries both versions in base85 (a 19 MB last.pt: 46 MB): session 18 persisted one every
  # 30 min and none of its work landed. So every commit is sized first, and none is made past
  # KEEP_MAX_MIB of diffs since KEEP_BASE (default: HEAD when keep started). keep 0: once, now.
  every=$(( ${STEPS[1]:-60} * 60 )) base=${KEEP_BASE:-$(git rev-parse HEAD)} max=$(( ${KEEP_MAX_MIB:-120} << 20 ))
  if [ "$every" -eq 0 ]; then keep_once; else while sleep "$every"; do keep_once; done; fi
  exit 0
fi
if [ "${STEPS[0]}" = persist ] || [ "${STEPS[0]}" = restore ]; then
  P=("${STEPS[@]:1}"); [ ${#P[@]} -eq 0 ] && P=("${MODELS[@]}")
  for m in "${P[@]}"; do "${STEPS[0]}" "$m"; done
  exit 0
fi
declare -A BUDGETS=([equigqnet]=$BUDGET [pointnetgpd_published]=$BUDGET_PUB [pointnetgpd_light]=$BUDGET
                    [graspgen]=$BUDGET [early_fusion_c]=$BUDGET_C [equigqnet_long]=$BUDGET
                    [equigqnet_full]=$BUDGET_FULL [equigqnet_k64]=$BUDGET_LOCAL [equigqnet_k128]=$BUDGET_LOCAL
                    [equigqnet_k64b]=$BUDGET_LOCAL [equigqnet_k64c]=$BUDGET_LOCAL [equigqnet_k64v3a]=$BUDGET_LOCAL [equigqnet_k64r]=$BUDGET_LOCAL [equigqnet_k64w]=$BUDGET_LOCAL [equigqnet_k64d]=$BUDGET_LOCAL [equigqnet_s64]=$BUDGET [equigqnet_s64rich]=$BUDGET [equigqnet_k64op]=$BUDGET_LOCAL [equigqnet_k64h]=$BUDGET_LOCAL [equigqnet_k64p]=$BUDGET_LOCAL [equigqnet_s64p]=$BUDGET [equigqnet_s64rich_long]=$BUDGET_RICHLONG)
if [ "${STEPS[0]}" = train ] && [ ${#STEPS[@]} -gt 1 ]; then  # train MODEL...: those runs only, in order
  freeze "$TRAIN" "$RUNS/data/train"
  for m in "${STEPS[@]:1}"; do train "$m" "${BUDGETS[$m]}"; [ "$m" = equigqnet ] && { select_one equigqnet || true; }; done
  exit 0
fi
want freeze && freeze "$TRAIN" "$RUNS/data/train"
if want train; then
  # two lanes, one core each (~12 h and ~8 h): EquiGQNet first, and its selection right after it
  # in the same lane, so that the product's model is known before the ablations finish
  # (then the light PointNetGPD, ~45 min, before the 8 h ablation: the cheap baseline it must beat)
  ( train equigqnet "$BUDGET"; select_one equigqnet || true; train pointnetgpd_light "$BUDGET"
    train early_fusion_c "$BUDGET_C" ) &
  ( train pointnetgpd_published "$BUDGET_PUB"; train graspgen "$BUDGET" ) &
  wait
fi
if [ "${STEPS[0]}" = c_eval ]; then
  # early fusion (c) under clients/replay/RESULTS.md O's reduced protocol (21 s a cell attempt at 2 threads
  # here, up to ~190 s on household objects at 1 thread): the lowest v2 validation loss picks the
  # checkpoint (not the cell); Table III on both val sets; the isolated suite on the project's test
  # objects, then on the household ones, episodes without clouds in RUNS/$m/cell (persist keeps them,
  # so a cell resumes on the next clone), each paired with the shipped EquiGQNet's same episodes.
  m=early_fusion_c; restore "$m"
  [ -f "$RUNS/$m/final.pt" ] || { echo "$m has not finished training (no $RUNS/$m/final.pt)"; exit 1; }
  best=$($PY -c "
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1] + '/metrics.jsonl') if l.strip()]
r = min(rows, key=lambda r: r['val_loss'])
print(sys.argv[1] + '/candidates/step-%07d.pt' % r['step'])" "$RUNS/$m")
  cp "$best" "$RUNS/$m/selected.pt" && echo "$m: selected $best (lowest v2 val loss)"
  for v in v2 v1; do  # ~15 + 6 min at 2 threads; a rerun (persist keeps the JSON) skips what it wrote
    d=$VAL; [ "$v" = v1 ] && d=$VAL_V1
    [ -f "$RUNS/$m/table3_${v}val.json" ] || \
      $EQ eval --data "$d" --json "$RUNS/$m/table3_${v}val.json" -w "$RUNS/$m/selected.pt" | tee "$RUNS/$m/table3_${v}val.txt"
  done
  SUITE=(--setting isolated --n-objects 20 --poses 5 --split test --seed 0 --server-nice 10 --viewpoint --precision fp32
         --no-clouds)
  for objs in pybullet household; do  # the project's test objects, then the held-out household ones (~35 min)
    pre=; [ "$objs" = household ] && pre=household-  # cell/paired.json is the test objects' (it came first)
    $EQ replay run "${SUITE[@]}" --objects "$objs" --torch-threads 1 --evaluator equigqnet \
      --weights model/weights/equigqnet.pt --out "$RUNS/cell/$objs-iso/shipped"
    $EQ replay run "${SUITE[@]}" --objects "$objs" --torch-threads "$THREADS" --evaluator early_fusion_c \
      --weights "$RUNS/$m/selected.pt" --job-budget 1200 --out "$RUNS/$m/cell/$objs"
    $EQ replay paired "equigqnet=$RUNS/cell/$objs-iso/shipped" "early_fusion_c=$RUNS/$m/cell/$objs" \
      --json "$RUNS/$m/cell/${pre}paired.json" | tee "$RUNS/$m/cell/${pre}paired.md"
  done
  exit 0
fi
rest_selection() {  # rest_selection NAME FINALISTS MISSING SAMPLES RUN...
  # The shipped weights and each RUN's checkpoints nearest SAMPLES (a space-separated list of grasp
  # samples) plus its end, in one rest selection in RUNS/NAME whose FINALISTS are ranked by pick
  # score. A RUN that has not finished: MISSING=fail stops, MISSING=skip leaves it out (said), so a
  # control can play while another run trains. Candidates are linked under names that say their
  # run (two runs' step numbers may coincide). The shipped weights' logs and pick labels are
  # equigqnet_k64w's persisted selection (same suite, seeds and weights). Resumable: the logs and
  # labels are copied to PERSIST/NAME after the selection and on any exit.
  local name=$1 fin=$2 missing=$3 samples=$4 m ck; shift 4
  SEL=$RUNS/$name SEL_P=$PERSIST/$name
  mkdir -p "$SEL/candidates" "$SEL/selection/final-seed1"
  [ -d "$SEL_P/selection" ] && cp -rn "$SEL_P/selection/." "$SEL/selection/"
  cp -rn "$PERSIST/equigqnet_k64w/selection/equigqnet" "$SEL/selection/"
  cp -rn "$PERSIST/equigqnet_k64w/selection/final-seed1/equigqnet" "$SEL/selection/final-seed1/"
  persist_sel() { mkdir -p "$SEL_P/selection"; cp -ru "$SEL/selection/." "$SEL_P/selection/"
                  rm -rf "$SEL_P/selection/server-logs" "$SEL_P/selection/equigqnet" "$SEL_P/selection/final-seed1/equigqnet"; }
  trap persist_sel EXIT  # the shipped weights' logs live in k64w's
  local C=(--candidate model/weights/equigqnet.pt)
  for m in "$@"; do
    restore "$m"
    if [ ! -f "$RUNS/$m/final.pt" ]; then
      echo "$m has not finished training (no $RUNS/$m/final.pt)$([ "$missing" = skip ] && echo ': left out')"
      [ "$missing" = skip ] && continue; exit 1
    fi
    for ck in $($PY -c "
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1] + '/metrics.jsonl') if l.strip()]
pick = {min(rows, key=lambda r: abs(r['seen_grasps'] - float(n)))['step'] for n in sys.argv[2].split()}
pick.add(rows[-1]['step'])
print(' '.join(sys.argv[1] + '/candidates/step-%07d.pt' % s for s in sorted(pick)))" "$RUNS/$m" "$samples"); do
      ln -sfn "$(realpath "$ck")" "$SEL/candidates/$m-${ck##*/}"
      C+=(--candidate "$SEL/candidates/$m-${ck##*/}")
    done
  done
  nice -n 10 $EQ replay select "$SEL" "${C[@]}" --finalists "$fin" --rank picks --label-workers "${LABEL_WORKERS:-2}" \
    --torch-threads 1 --settle rest --out "$SEL/selection" --no-copy | tee "$SEL/select.txt"
}
if [ "${STEPS[0]}" = select_x ]; then
  # clients/replay/RESULTS.md X, plan part 4: the from-scratch pair's checkpoints nearest 400k, 600k,
  # 800k, 1.0M and 1.2M samples plus each run's end; 4 finalists.
  rest_selection x_select 4 fail "400e3 600e3 800e3 1.0e6 1.2e6" equigqnet_s64 equigqnet_s64rich
  exit 0
fi
if [ "${STEPS[0]}" = select_y ]; then
  # clients/replay/RESULTS.md Y, plan item 3.2: the checkpoints nearest 200k samples and the ends of
  # equigqnet_k64c (the plain continuation, the control) and equigqnet_k64op (the same plus the
  # labelled picks); all of them play both rounds.
  rest_selection y_select 5 skip "200e3" equigqnet_k64c equigqnet_k64op
  exit 0
fi
if want select; then
  for m in "${MODELS[@]}"; do select_one "$m"; done
fi
if want table; then
  W=(); for m in "${MODELS[@]}"; do W+=(-w "$RUNS/$m/selected.pt"); done
  nice -n 10 $EQ eval --data "$VAL" --json "$RUNS/table3_v2.json" "${W[@]}" | tee "$RUNS/table3_v2.txt"
  nice -n 10 $EQ eval --data "$VAL_V1" --json "$RUNS/table3_v1.json" "${W[@]}" | tee "$RUNS/table3_v1.txt"
fi
if want map; then
  # 10 val objects (5 + 5 household) x 2 closing-axis yaws; Spearman of q with the simulated robustness,
  # mean +- SE and paired against EquiGQNet (bench/robustness_maps.py); the ground truth is cached per map
  W=(); for m in equigqnet equigqnet_long pointnetgpd_light pointnetgpd_published graspgen; do
    [ -f "$RUNS/$m/selected.pt" ] && W+=(-w "$RUNS/$m/selected.pt"); done
  nice -n 10 $PY -m bench.robustness_maps "${W[@]}" --objects pybullet:5,household:5 --yaw 0 --yaw 90 \
    --grid 41 --gt-grid 15 --trials 25 --out "$RUNS/maps" | tee "$RUNS/maps.txt"
fi
if want cell; then
  # The issue's cell: paper CEM budget, admissibility on (the defaults), 100 isolated trials + 20
  # cluttered scenes on the test split of the project's objects, and again on held-out household
  # meshes; then every model against EquiGQNet on the same scenes (paired cluster bootstrap).
  SUITE=(--setting both --n-objects 20 --poses 5 --scenes 20 --split test --torch-threads 1 --server-nice 10)
  for objs in pybullet household; do
    for m in "${MODELS[@]}"; do
      $EQ replay run "${SUITE[@]}" --objects "$objs" --evaluator "${LABEL[$m]}" --weights "$RUNS/$m/selected.pt" \
        --out "$RUNS/cell/$objs/$m" >> "$RUNS/cell-$objs-$m.log" 2>&1
    done
    P=(); for m in "${MODELS[@]}"; do [ "$m" = equigqnet ] || P+=("$m=$RUNS/cell/$objs/$m"); done
    $EQ replay paired "equigqnet=$RUNS/cell/$objs/equigqnet" "${P[@]}" --json "$RUNS/cell/$objs/paired.json" \
      | tee "$RUNS/cell/$objs/paired.md"
  done
fi
