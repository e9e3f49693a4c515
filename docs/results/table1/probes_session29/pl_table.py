"""Session 29's table: BC, ATM and SAMTM on 5 demos + 242 pseudo-labelled videos (the ridge
labels), on Table 1's episodes (seeds 100000-100039, horizon 150), three training seeds each.

    T=/work/data/t29 T30=/work/data/t30 python pl_table.py

Reads $T/table-NAME/ (evaluate's output; $T30 for BC's seeds 1 and 2, session 30's run_d.sh)
for the runs below, writes into
docs/results/table1/: pl_table.md and pl_table.json (success per training seed, pooled with
its Wilson interval, success within 100 steps, the training run's validation), episodes_pl/NAME.json (the per-episode
records without their per-step traces and latencies) and pl_success.png (success per method beside the paper's).
Missing runs are reported as missing.
"""
import json, os, re, sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
OUT = os.path.abspath(os.path.join(HERE, ".."))
sys.path.insert(0, os.path.join(HERE, "../../../../integrations/maniskill/eval"))
from wilson import wilson_interval  # noqa: E402

T = os.environ.get("T", "/work/data/t29")
T30 = os.environ.get("T30", "/work/data/t30")
PAPER = {"bc": 0.225, "atm": 0.550, "samtm": 0.650}
ROWS = [  # method, label, runs (training seeds 0, 1, 2)
    ("bc", "BC (tracks zeroed)", ["rlbc", "t30:rlbcs1", "t30:rlbcs2"]),
    ("atm", "ATM (grid points)", ["rlatmh", "rlatmhs1", "rlatmhs2"]),
    ("samtm", "SAMTM (mask points)", ["rlbgh", "rlbghs1", "rlbghs2"]),
]


def where(run):
    """(data folder, run name) of a ROWS entry: NAME in $T, t30:NAME in $T30."""
    return (T30, run[4:]) if run.startswith("t30:") else (T, run)


def validation(folder, name):
    """The training run's last validation action MSE, from its log."""
    try:
        log = open(f"{folder}/policy-{name}.log").read()
    except OSError:
        return None
    m = re.findall(r"validation action MSE ([0-9.]+)", log)
    return float(m[-1]) if m else None


def episode_records(folder, name):
    """The run's per-episode records without their per-step traces and latencies."""
    eps = []
    for f in sorted(os.listdir(f"{folder}/table-{name}/episodes")):
        d = json.load(open(f"{folder}/table-{name}/episodes/{f}"))
        for k in ("trace", "latencies_us", "phases_us", "service_us"):  # per step
            d.pop(k, None)
        eps.append(d)
    return eps


def write_atomic(path, text):
    with open(path + ".tmp", "w") as f:
        f.write(text)
    os.replace(path + ".tmp", path)


def build(rows, where, tag, title):
    """Writes {tag}_table.md/.json, episodes_{tag}/RUN.json and {tag}_success.png into OUT for
    ROWS (method, label, runs), each run's folder and name from WHERE(run). Success at the
    horizon per training seed, pooled with its Wilson interval, success within the registered
    100 steps pooled, the training run's validation."""
    os.makedirs(f"{OUT}/episodes_{tag}", exist_ok=True)
    table, md = [], []
    md += ["| method | seed 0 | seed 1 | seed 2 | pooled [Wilson 95 %] | within 100 steps | validation (per seed) | paper |",
           "|---|---|---|---|---|---|---|---|"]
    for key, label, runs in rows:
        cells, s_all, n_all, k100, vals = [], 0, 0, 0, []
        for run in runs:
            folder, name = where(run)
            path = f"{folder}/table-{name}/summary.json"
            if not os.path.exists(path):
                cells.append("missing")
                continue
            s = json.load(open(path))
            cells.append(f"{s['successes']}/{s['episodes']}")
            s_all += s["successes"]; n_all += s["episodes"]
            eps = episode_records(folder, name)
            k100 += sum(bool(e["success"]) and e["steps"] <= 100 for e in eps)
            write_atomic(f"{OUT}/episodes_{tag}/{name}.json", json.dumps(eps, indent=1))
            vals.append(validation(folder, name))
        cells += ["not run"] * (3 - len(cells))
        lo, hi = wilson_interval(s_all, n_all) if n_all else (None, None)
        pooled = f"{s_all}/{n_all} = {s_all / n_all:.3f} [{lo:.2f}, {hi:.2f}]" if n_all else "-"
        within = f"{k100}/{n_all} = {k100 / n_all:.3f}" if n_all else "-"
        vtxt = " / ".join(f"{v:.4f}" for v in vals if v is not None)
        md.append(f"| {label} | " + " | ".join(cells) + f" | {pooled} | {within} | {vtxt} | {PAPER[key]} |")
        table.append({"method": key, "label": label, "runs": runs, "per_seed": cells,
                      "successes": s_all, "episodes": n_all, "wilson95": [lo, hi],
                      "successes_within_100": k100, "validation": vals})
    write_atomic(f"{OUT}/{tag}_table.md", "\n".join(md) + "\n")
    write_atomic(f"{OUT}/{tag}_table.json", json.dumps(table, indent=1))
    plot(table, f"{OUT}/{tag}_success.png", title)
    print("\n".join(md))


def plot(table, path, title):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(1.6 + 1.5 * len(table), 3.4), dpi=110)
    for i, r in enumerate(table):
        if r["episodes"]:
            rate = r["successes"] / r["episodes"]
            lo, hi = r["wilson95"]
            ax.bar(i - 0.18, rate, 0.36, color="tab:blue", label="this repo (samtm), pooled over training seeds" if i == 0 else None)
            ax.errorbar(i - 0.18, rate, yerr=[[rate - lo], [hi - rate]], color="k", capsize=4)
        ax.bar(i + 0.18, PAPER[r["method"]], 0.36, color="tab:gray", label="paper (Table 1)" if i == 0 else None)
    ax.set_xticks(range(len(table)), [r["label"].split(" (")[0] for r in table])
    ax.set_ylim(0, 1)
    ax.set_ylabel("success rate (Wilson 95 %)")
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    tmp = path[:-4] + ".tmp.png"
    fig.savefig(tmp)
    os.replace(tmp, path)


if __name__ == "__main__":
    build(ROWS, where, "pl", "PullCubeTool-v1, 5 demos + 242 pseudo-labelled videos")
