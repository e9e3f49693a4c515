"""The data-efficiency curve on probe G's demos (run_curve_g.sh, run_curve_bc_g.sh): success
on the table's episodes (seeds 100000-100039, horizon 150; seed 0 of each) against the number
of action-labelled demos, for SAMTM, ATM and BC. Missing runs are left out.

    T=/work/data/t35g ~/.cache/samtm/venv/bin/python curve_g.py

Writes curve_g.md, curve_g.json and curve_g.png into docs/results/table1/."""
import json
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "../probes_session29"))
import pl_table  # noqa: E402

T = os.environ.get("T", "/work/data/t35g")
OUT = pl_table.OUT
COUNTS = [5, 10, 25, 50]
METHODS = {"samtm": ("SAMTM", lambda n: "g" if n == 5 else f"gn{n}"),
           "atm": ("ATM", lambda n: "atmg" if n == 5 else f"atmgn{n}"),
           "bc": ("BC", lambda n: "bcg" if n == 5 else f"bcgn{n}")}


def main():
    rows, md = {}, ["| demos | " + " | ".join(label for label, _ in METHODS.values()) + " |",
                    "|---|" + "---|" * len(METHODS)]
    for key, (label, run) in METHODS.items():
        rows[key] = []
        for n in COUNTS:
            path = f"{T}/table-{run(n)}/summary.json"
            if os.path.exists(path):
                s = json.load(open(path))
                lo, hi = pl_table.wilson_interval(s["successes"], s["episodes"])
                rows[key].append({"demos": n, "run": run(n), "successes": s["successes"],
                                  "episodes": s["episodes"], "wilson95": [lo, hi]})
    for n in COUNTS:
        cells = []
        for key in METHODS:
            r = next((r for r in rows[key] if r["demos"] == n), None)
            cells.append(f"{r['successes']}/{r['episodes']} [{r['wilson95'][0]:.2f}, {r['wilson95'][1]:.2f}]" if r else "not run")
        md.append(f"| {n} | " + " | ".join(cells) + " |")
    pl_table.write_atomic(f"{OUT}/curve_g.md", "\n".join(md) + "\n")
    pl_table.write_atomic(f"{OUT}/curve_g.json", json.dumps(rows, indent=1))
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(5.5, 3.4), dpi=110)
    for key, (label, _) in METHODS.items():
        pts = rows[key]
        if not pts:
            continue
        x = [p["demos"] for p in pts]
        y = [p["successes"] / p["episodes"] for p in pts]
        err = [[yy - p["wilson95"][0] for yy, p in zip(y, pts)], [p["wilson95"][1] - yy for yy, p in zip(y, pts)]]
        ax.errorbar(x, y, yerr=err, marker="o", capsize=3, label=label)
    ax.set_xscale("log")
    ax.set_xticks(COUNTS, [str(n) for n in COUNTS])
    ax.minorticks_off()  # the log axis's minor labels (2x10^1, ...) crowd the counts
    ax.set_ylim(0, 1)
    ax.set_xlabel("action-labelled demos (the other videos pseudo-labelled)")
    ax.set_ylabel("success (40 episodes, Wilson 95 %)")
    ax.set_title("PullCubeTool-v1, probe G's demos, seed 0", fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(f"{OUT}/curve_g.tmp.png")
    os.replace(f"{OUT}/curve_g.tmp.png", f"{OUT}/curve_g.png")
    print("\n".join(md))


if __name__ == "__main__":
    main()
