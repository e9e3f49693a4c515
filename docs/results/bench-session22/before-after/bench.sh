#!/usr/bin/env bash
# Issue 11's figures, one quiet run: the experiment's processes are paused (SIGSTOP) around it.
set -uo pipefail
cd /work/main
out=docs/results/bench-session22
B=target/release
/work/logs22/pause.sh STOP > /dev/null
echo "== $(date -u +%H:%M:%S) load: $(cat /proc/loadavg)"
echo "== training, the issue's sizes (defaults)" 
$B/samtm-train bench --iters 5 --warmup 2 --rounds 5 2>&1 | tee $out/train_defaults.txt
echo "== training, Table 1 sizes"
$B/samtm-train bench --batch 32 --planner-dims docs/results/table1/planner_wide_noreg.json --policy-batch 16 --window 2 --iters 6 --warmup 2 --rounds 5 2>&1 | tee $out/train_table1.txt
for b in 1 4 8; do
  echo "== infer samtm-small batch $b"
  RAYON_NUM_THREADS=1 $B/samtm-bench infer --preset samtm-small --variant samtm --batch $b --iters 30 --warmup 5 2>&1 | tee $out/infer_small_b$b.txt
done
echo "== infer atm"
$B/samtm-bench infer --preset atm --variant atm --iters 8 --warmup 1 2>&1 | tee $out/infer_atm.txt
echo "== $(date -u +%H:%M:%S) perf"
perf record -F 999 -g -o /work/logs22/perf.data $B/samtm-train bench --batch 32 --planner-dims docs/results/table1/planner_wide_noreg.json --policy-batch 16 --window 2 --iters 6 --warmup 2 --python /bin/false > /work/logs22/perf_bench.txt 2>&1
perf report -i /work/logs22/perf.data --no-children --percent-limit 0.8 --stdio 2>/dev/null | grep -E "^ +[0-9]" | head -30 > $out/perf_top.txt
cat $out/perf_top.txt
echo "== $(date -u +%H:%M:%S) done"
/work/logs22/pause.sh CONT > /dev/null
