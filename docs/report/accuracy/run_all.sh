#!/bin/sh
# Issue 10's comparison on the three sets, as run for docs/report/accuracy.md (1 torch thread each;
# the three lines are independent and were run side by side on the shared 2 cores).
set -e
PY=${PY:-.venv/bin/python}
C=docs/report/accuracy/compare.py
ZOO=../shared/data/real/biomechzoo
case "$1" in
synthetic)  # paper protocol, the recipe of round one's lr-1e-3 run (4 epochs x 3200 windows, lr 1e-3)
  $PY $C --data synthetic --archs persistence,constant-velocity,focalgatednet-anchored,focalgatednet,nlinear \
    --seeds 0,1,2 --out docs/report/accuracy/synthetic ;;
uci)  # the one-subject UCI recording, paper protocol, every window; 800 windows per epoch (a quarter of round one)
  $PY $C --data ../shared/data/real/uci_lowerlimb_1Nmar.txt --format uci_lowerlimb \
    --archs persistence,constant-velocity,focalgatednet-anchored,focalgatednet,nlinear,lstm \
    --seeds 0,1,2 --max-train-windows 800 --train-stride 1 --eval-stride 1 --out docs/report/accuracy/uci ;;
biomechzoo)  # leave-one-subject-out, 3 held-out subjects (fold i: seed i), EMG envelope; 800 windows per epoch
  $PY $C --data $ZOO --protocol loso --held-out HC030,HC038,HC044 --envelope \
    --archs persistence,constant-velocity,focalgatednet-anchored,focalgatednet,nlinear,lstm \
    --seeds 0,1,2 --paired-seeds --max-train-windows 800 --eval-stride 5 --out docs/report/accuracy/biomechzoo ;;
uci-zoo|biomechzoo-zoo|uci-30min)  # every zoo model and both floors, 3 seeds, in 2 processes side by side (the
  # attention models split 6 + 6 between them), then one pass that writes the tables. The -zoo targets: 400 steps
  # (4 x 3200 windows), resuming from the stored runs; uci-30min: UCI in at most 30 min of wall-clock on 2 idle
  # cores, 144 steps (4 x 1152 windows), into its own folder (docs/report/accuracy.md, section 3c)
  ALL=persistence,constant-velocity,nlinear,dlinear,lstm,gru,focalgatednet-anchored,focalgatednet,focalgatednet-glu-only,focalgatednet-dcf-only,transformer,focalgatednet-anchored-persistence,focalgatednet-anchored-step1,focalgatednet-anchored-free-blend,focalgatednet-anchored-slope,focalgatednet-anchored-slope-ramp20,focalgatednet-anchored-slope-cv1,informer,autoformer
  HALF1=persistence,constant-velocity,nlinear,dlinear,lstm,focalgatednet-anchored,focalgatednet-glu-only,transformer,informer,focalgatednet-anchored-persistence,focalgatednet-anchored-slope-ramp20,focalgatednet-anchored-free-blend
  HALF2=gru,focalgatednet,focalgatednet-dcf-only,focalgatednet-anchored-step1,focalgatednet-anchored-slope,focalgatednet-anchored-slope-cv1,autoformer
  UCI="--data ../shared/data/real/uci_lowerlimb_1Nmar.txt --format uci_lowerlimb --seeds 0,1,2 --train-stride 1 --eval-stride 1"
  case "$1" in
  uci-zoo) set -- $UCI --max-train-windows 3200 --out docs/report/accuracy/uci-3200 ;;
  uci-30min) set -- $UCI --max-train-windows 1152 --out "${OUT:-docs/report/accuracy/uci-30min}" ;;
  *) set -- --data $ZOO --protocol loso --held-out HC030,HC038,HC044 --envelope --seeds 0,1,2 --paired-seeds \
      --max-train-windows 3200 --eval-stride 5 --out docs/report/accuracy/biomechzoo-3200 ;;
  esac
  $PY $C --archs $HALF1 "$@" > /dev/null & first=$!
  $PY $C --archs $HALF2 "$@" > /dev/null
  wait $first
  $PY $C --archs $ALL "$@" ;;
*) echo "usage: $0 synthetic|uci|biomechzoo|uci-zoo|biomechzoo-zoo|uci-30min" >&2; exit 2 ;;
esac
