#!/bin/bash
# Copies the shared warm-up of the two `off` runs (README.md) and resumes both to 20,000, as soon as that
# warm-up (pid 29719 then) has ended. Paths as in lane.sh (the first version named that machine's absolute
# paths: git show ac2bfb2:docs/results/cr-options/off2.sh).
T="$(git rev-parse --show-toplevel)/runs"
R=$T/w19; B=$R/bear_pp__walker2d-ER7__s0__behaviour__off; D=$R/bear_pp__walker2d-ER7__s0__dataset__off
while kill -0 29719 2>/dev/null; do sleep 10; done
echo "$(date -u +%FT%T) end shared warm-up (pid 29719)" >> $R/times.log
cd "$T/frozen"
rm -rf $D && cp -r $B $D && python - "$D" <<'PY'
import json, os, sys
p = os.path.join(sys.argv[1], "config.json"); c = json.load(open(p))
c.update(cr_action="dataset", run_name=os.path.basename(sys.argv[1]))
json.dump(c, open(p, "w"), indent=2)
PY
cp $B.log $D.log
echo "$(date -u +%FT%T) start resumes of both off runs to 20000" >> $R/times.log
python bear_pp.py --resume $D --total-updates 20000 >> $D.log 2>&1 &
python bear_pp.py --resume $B --total-updates 20000 >> $B.log 2>&1
wait
echo "$(date -u +%FT%T) end both off runs" >> $R/times.log
