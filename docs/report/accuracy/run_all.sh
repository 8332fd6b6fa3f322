#!/bin/sh
# The accuracy tables of docs/report/accuracy.md, one target each, written to docs/results/accuracy/<target>/
# (summary.json with its provenance, report.md). Design targets score the validation people (or, on one
# person, the validation part of the recording) and choose; the final targets score the test people once.
#
#   docs/report/accuracy/run_all.sh TARGET        # biomechzoo-design | uci-design | synthetic-design |
#                                                 # biomechzoo | biomechzoo-knee-only | uci | uci-knee-only | synthetic
#   TINY=1 OUT=/tmp/x docs/report/accuracy/run_all.sh TARGET   # seconds: what CI runs for every target
#
# Two targets may run side by side on two cores (each uses one torch thread); timings are not their point.
# ARCHS=a,b runs a subset of a target's models (to split one target across two processes): stored runs
# resume, so a last run without ARCHS trains nothing new and writes the whole table.
set -e
PY=${PY:-.venv/bin/python}
C=docs/report/accuracy/compare.py
DATA=${DATA:-../shared/data/real}
OUT=${OUT:-docs/results/accuracy}
TINY_ARGS=""
[ -n "$TINY" ] && TINY_ARGS="--epochs 1 --max-train-windows 32 --test-windows 64 --synthetic-minutes 0.1 --seeds 0"
# The served variant, chosen on the validation data of every set (docs/report/accuracy.md, "Choosing the variant").
SERVED=focalgatednet-anchored-slope
# The design candidates still in the zoo; the anchored variants that lost (their rows in the committed design
# tables) were deleted after the design runs: `git checkout` the commit in those tables' provenance to rerun them.
CANDIDATES=persistence,constant-velocity,$SERVED,focalgatednet,nlinear,lstm
FINAL=persistence,constant-velocity,$SERVED,focalgatednet
# Test people drawn before any run of this round among those no earlier report scored; validation people the rest
# of the earlier design folds. Strides prime to the held knee's period (10 frames at 100 Hz, 20 at 50 Hz).
ZOO="--data $DATA/biomechzoo --format biomechzoo --protocol loso --test-people HC003,HC034,HC042 --val-people HC030,HC038,HC044 --envelope"
UCI="--data $DATA/uci_lowerlimb_1Nmar.txt --format uci_lowerlimb"
SYN="--data synthetic --eval-stride 7"
if [ $# -ne 1 ]; then
  echo "$0: one target, no other arguments (TINY=1, OUT=DIR, DATA=DIR and PY=python are the knobs)" >&2; exit 2
fi
target=$1
case "$target" in
biomechzoo-design) set -- $ZOO --score val --archs $CANDIDATES --seeds 0 ;;
uci-design) set -- $UCI --score val --archs $CANDIDATES --seeds 0 ;;
synthetic-design) set -- $SYN --score val --archs $CANDIDATES --seeds 0 ;;
biomechzoo) set -- $ZOO --archs $FINAL --seeds 0,1,2 ;;
biomechzoo-knee-only) set -- $ZOO --knee-only --archs persistence,constant-velocity,$SERVED --seeds 0,1,2 ;;
uci) set -- $UCI --archs $FINAL --seeds 0,1,2 ;;
uci-knee-only) set -- $UCI --knee-only --archs persistence,constant-velocity,$SERVED --seeds 0,1,2 ;;
synthetic) set -- $SYN --archs $FINAL --seeds 0,1,2 ;;
*) echo "usage: $0 biomechzoo-design|uci-design|synthetic-design|biomechzoo|biomechzoo-knee-only|uci|uci-knee-only|synthetic" >&2
   exit 2 ;;
esac
$PY $C "$@" $TINY_ARGS ${ARCHS:+--archs $ARCHS} --out "$OUT/$target"
