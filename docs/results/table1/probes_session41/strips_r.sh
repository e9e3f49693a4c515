#!/bin/bash
# Session 41: rollout strips for r_table.md (single-episode reruns on the table's seeds of one
# success and one failure per method's seed-0 head, the seeds from the table's per-episode
# records; BC's seed 0 has no success, so its success strip comes from the first BC seed that
# has one, if any), copied into docs/results/table1/ as rollout_r_{method}_{success,failure}.png.
# A rerun's outcome is checked against the table's record of that episode.
source "$(dirname "${BASH_SOURCE[0]}")/../probes_session35/common.sh"
export T=${DATA:-/work/data/t39q}
strip r 100000 samtm r; strip r 100004 samtm r
strip atmr 100000 atm r; strip atmr 100001 atm r
strip bcr 100000 bc r
for run in bcrs1 bcrs2; do
  seed=$(python3 -c "
import glob, json
ok = [f for f in sorted(glob.glob('$T/table-$run/episodes/*.json')) if json.load(open(f))['success']]
print(ok[0].split('seed')[-1][:-5] if ok else '')" 2>/dev/null)
  [ -n "$seed" ] && { strip $run $seed bc r; break; }
done
