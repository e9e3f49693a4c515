#!/usr/bin/env bash
# Issue 11 before (50138de, before samtm's kernels) and after (HEAD), alternated in one quiet run;
# the experiment's processes paused (SIGSTOP) around it. Each training bench has PyTorch beside it.
set -uo pipefail
cd /work/main
out=docs/results/bench-session22/before-after
mkdir -p $out
OLD=/work/old11/target/release
NEW=target/release
/work/logs22/pause.sh STOP > /dev/null
echo "== $(date -u +%H:%M:%S) load: $(cat /proc/loadavg)"
for r in 1 2 3; do
  echo "== round $r: before"; $OLD/samtm-train bench --iters 5 --warmup 2 2>&1 | grep -E "^(planner|policy|net)"
  echo "== round $r: after";  $NEW/samtm-train bench --iters 5 --warmup 2 2>&1 | grep -E "^(planner|policy|net)"
done
for b in 1 4 8; do
  echo "== infer samtm-small batch $b: before"; RAYON_NUM_THREADS=1 $OLD/samtm-bench infer --preset samtm-small --variant samtm --batch $b --iters 30 --warmup 5 --no-pytorch 2>&1 | grep -E "^step"
  echo "== infer samtm-small batch $b: after";  RAYON_NUM_THREADS=1 $NEW/samtm-bench infer --preset samtm-small --variant samtm --batch $b --iters 30 --warmup 5 2>&1 | grep -E "^step"
done
echo "== infer atm: before"; $OLD/samtm-bench infer --preset atm --variant atm --iters 8 --warmup 1 --no-pytorch 2>&1 | grep -E "^step"
echo "== infer atm: after";  $NEW/samtm-bench infer --preset atm --variant atm --iters 8 --warmup 1 2>&1 | grep -E "^step"
echo "== $(date -u +%H:%M:%S) perf, before"
perf record -F 999 -g -o /work/logs22/perf_before.data $OLD/samtm-train bench --iters 5 --warmup 1 --python /bin/false > /dev/null 2>&1
perf report -i /work/logs22/perf_before.data --no-children --percent-limit 1.5 --stdio 2>/dev/null | grep -E "^ +[0-9]" | head -20 | tee $out/perf_top_before.txt
echo "== perf, after"
perf record -F 999 -g -o /work/logs22/perf_after.data $NEW/samtm-train bench --iters 5 --warmup 1 --python /bin/false > /dev/null 2>&1
perf report -i /work/logs22/perf_after.data --no-children --percent-limit 1.5 --stdio 2>/dev/null | grep -E "^ +[0-9]" | head -20 | tee $out/perf_top_after.txt
echo "== $(date -u +%H:%M:%S) done"
/work/logs22/pause.sh CONT > /dev/null
