#!/bin/bash
# Issue 19 lanes (2 at a time), from the frozen worktree at 666ae54. Usage: lane.sh WAIT_PID "action warmup" ...
waitpid=$1; shift
while [ "$waitpid" != 0 ] && kill -0 $waitpid 2>/dev/null; do sleep 20; done
cd /work/frozen
for combo in "$@"; do
  set -- $combo
  name="bear_pp__walker2d-ER7__s0__${1}__${2}"
  echo "$(date -u +%FT%T) start $name" >> /work/main/runs/w19/times.log
  python bear_pp.py --dataset /work/main/runs/study-data/walker2d-ER7-1000000.npz --seed 0 \
    --total-updates 20000 --warmup-steps 10000 --eval-every 5000 --eval-episodes 5 \
    --save-every 5000 --threads 1 --gp-closed-form --cr-action $1 --cr-warmup $2 \
    --runs-dir /work/main/runs/w19 --run-name $name > /work/main/runs/w19/$name.log 2>&1
  echo "$(date -u +%FT%T) end $name rc=$?" >> /work/main/runs/w19/times.log
done
