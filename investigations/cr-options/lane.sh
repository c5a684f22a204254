#!/bin/bash
# Lanes (2 at a time) of run.sh's runs, with the trainer of commit 666ae54 checked out in runs/frozen
# (`git worktree add runs/frozen 666ae54`); the data and run folders stay in the repository's runs/.
# Usage: lane.sh WAIT_PID "action warmup" ...   (the first version named that machine's absolute paths:
# git show ac2bfb2:docs/results/cr-options/lane.sh)
waitpid=$1; shift
while [ "$waitpid" != 0 ] && kill -0 $waitpid 2>/dev/null; do sleep 20; done
R="$(git rev-parse --show-toplevel)/runs"
cd "$R/frozen"
for combo in "$@"; do
  set -- $combo
  name="bear_pp__walker2d-ER7__s0__${1}__${2}"
  echo "$(date -u +%FT%T) start $name" >> $R/w19/times.log
  python bear_pp.py --dataset $R/study-data/walker2d-ER7-1000000.npz --seed 0 \
    --total-updates 20000 --warmup-steps 10000 --eval-every 5000 --eval-episodes 5 \
    --save-every 5000 --threads 1 --gp-closed-form --cr-action $1 --cr-warmup $2 \
    --runs-dir $R/w19 --run-name $name > $R/w19/$name.log 2>&1
  echo "$(date -u +%FT%T) end $name rc=$?" >> $R/w19/times.log
done
