"""Session 35's rows on probe G's demos, on Table 1's episodes (seeds 100000-100039, horizon
150), three training seeds each: SAMTM with mask points on both views (GW: planner-gw, the
shipped head's recipe, capped ridge labels) and ATM (planner-atm, the same head flags); BC not
run yet. Success per training seed, pooled with its Wilson interval; missing runs reported.

    T=/work/data/t35g python table_g.py   # writes table_g.md and table_g.json here"""
import json
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "../../../../integrations/maniskill/eval"))
from wilson import wilson_interval  # noqa: E402

T = os.environ.get("T", "/work/data/t35g")
PAPER = {"bc": 0.225, "atm": 0.550, "samtm": 0.650}
ROWS = [
    ("samtm", "SAMTM, mask points on both views (GW)", ["gw", "gws1", "gws2"]),
    ("atm", "ATM (grid points)", ["atmg", "atmgs1", "atmgs2"]),
    ("bc", "BC (tracks zeroed)", []),
]
out, lines = {}, ["| method | seed 0 | seed 1 | seed 2 | pooled | Wilson 95 % | paper |", "|---|---|---|---|---|---|---|"]
for key, label, runs in ROWS:
    per = []
    for run in runs:
        path = f"{T}/table-{run}/summary.json"
        s = json.load(open(path)) if os.path.exists(path) else None
        per.append(None if s is None or s.get("episodes") != 40 else s["successes"])
    done = [k for k in per if k is not None]
    k, n = sum(done), 40 * len(done)
    lo, hi = wilson_interval(k, n) if n else (float("nan"), float("nan"))
    out[key] = {"label": label, "runs": runs, "successes": per, "pooled": [k, n],
                "wilson95": [round(lo, 3), round(hi, 3)] if n else None, "paper": PAPER[key]}
    cells = [f"{x}/40" if x is not None else "not run" for x in per] + ["not run"] * (3 - len(per))
    pooled = f"{k}/{n} = {k / n:.2f}" if n else "not run"
    interval = f"[{lo:.2f}, {hi:.2f}]" if n else ""
    lines.append(f"| {label} | " + " | ".join(cells) + f" | {pooled} | {interval} | {PAPER[key]} |")
open(os.path.join(HERE, "table_g.md"), "w").write("\n".join(lines) + "\n")
json.dump(out, open(os.path.join(HERE, "table_g.json"), "w"), indent=1)
print("\n".join(lines))
