#!/bin/bash
# Do two versions of the trainers give the same numbers? Runs, with the trainers in CODE_DIR, into OUT_DIR:
#   td3   TD3BC++, 10,000 updates, an evaluation every 2,500
#   td3r  the same run stopped at 5,000 (its checkpoint) and continued with --resume
#   bear  BEAR++ (warm-up 1,000), 3,000 updates, an evaluation every 1,000
#   bearr the same run stopped by SIGINT once its first checkpoint exists, then --resume
# on DATASET (docs/lab.md's data/hopper-ER5-50k.npz). Run it for the old and the new code on one machine, then
#   cmp OLD/td3/progress.csv NEW/td3/progress.csv   (and td3r, bear, bearr; td3 = td3r, bear = bearr too)
# Usage: benchmarks/same_numbers.sh CODE_DIR OUT_DIR DATASET
set -e
C=$(realpath "$1"); O=$(realpath -m "$2"); D=$(realpath "$3")
mkdir -p "$O"
cd "$O"
python "$C/td3bc_pp.py" --dataset "$D" --total-updates 10000 --eval-every 2500 --runs-dir "$O" --run-name td3 > td3.log 2>&1
python "$C/td3bc_pp.py" --dataset "$D" --total-updates 5000 --eval-every 2500 --save-every 5000 --runs-dir "$O" \
    --run-name td3r > td3r.log 2>&1
python "$C/td3bc_pp.py" --resume "$O/td3r" --total-updates 10000 >> td3r.log 2>&1
python "$C/bear_pp.py" --dataset "$D" --total-updates 3000 --eval-every 1000 --warmup-steps 1000 --runs-dir "$O" \
    --run-name bear > bear.log 2>&1
python "$C/bear_pp.py" --dataset "$D" --total-updates 3000 --eval-every 1000 --warmup-steps 1000 --save-every 1000 \
    --runs-dir "$O" --run-name bearr > bearr.log 2>&1 &
P=$!
while [ ! -f "$O/bearr/checkpoint.pt" ]; do kill -0 $P 2>/dev/null || break; sleep 1; done  # until its first save
kill -INT $P 2>/dev/null || true
wait $P || true
python "$C/bear_pp.py" --resume "$O/bearr" >> bearr.log 2>&1
echo "done: $O"
