#!/bin/bash
# The four W combinations, walker2d ER7 seed 0, warm-up 10k + 10k RL updates. Run from the repository root
# (the committed first version named that machine's absolute paths: git show ac2bfb2:docs/results/cr-options/run.sh).
cd "$(git rev-parse --show-toplevel)"
mkdir -p runs/w19
for combo in "behaviour weighted" "dataset weighted" "behaviour off" "dataset off"; do
  set -- $combo
  name="bear_pp__walker2d-ER7__s0__${1}__${2}"
  echo "$(date -u +%FT%T) start $name" >> runs/w19/times.log
  python bear_pp.py --dataset runs/study-data/walker2d-ER7-1000000.npz --seed 0 \
    --total-updates 20000 --warmup-steps 10000 --eval-every 5000 --eval-episodes 5 \
    --save-every 5000 --threads 1 --gp-closed-form --cr-action $1 --cr-warmup $2 \
    --runs-dir runs/w19 --run-name $name > runs/w19/$name.log 2>&1
  echo "$(date -u +%FT%T) end $name rc=$?" >> runs/w19/times.log
done
