"""Writes the Table 1 results (results.md, results.json, plots, strips, per-episode records)
from an experiment folder made by table1.py. Only what exists is reported; a stage that has
not run yet appears as "not run".

    table1_results.py --data DIR --out docs/results/table1 [--horizon H]
"""
from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import struct
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "eval"))
from wilson import wilson_interval  # noqa: E402

PAPER = {"bc": 0.225, "atm": 0.550, "samtm": 0.650}
METHODS = [("bc", "BC (tracks zeroed)"), ("atm", "ATM (grid points)"), ("samtm", "SAMTM (mask points)")]


def sanity_runs(data: str) -> list[tuple[str, str]]:
    """Every policy run named after its method and demo count (table1's sanity stages: bc50,
    samtm245, ...), by demo count then method."""
    found = []
    folder = os.path.join(data, "policies")
    for name in os.listdir(folder) if os.path.isdir(folder) else []:
        m = re.fullmatch(r"(bc|atm|samtm)(\d+)", name)
        if m:
            found.append((int(m.group(2)), [k for k, _ in METHODS].index(m.group(1)), name))
    labels = dict(METHODS)
    return [(name, f"{labels[name.rstrip('0123456789')].split(' (')[0]}, {n} demos")
            for n, _, name in sorted(found)]


def demos_of(name: str) -> int:
    """The demo count in a run's name; the table's own runs (bc, atm, samtm) use 5."""
    digits = name.lstrip("abcdefghijklmnopqrstuvwxyz")
    return int(digits) if digits else 5


def episode_meta(path: str) -> dict:
    """The `meta` JSON of an episode file, read from the safetensors header only."""
    with open(path, "rb") as f:
        n = struct.unpack("<Q", f.read(8))[0]
        header = json.loads(f.read(n))
    return json.loads(header["__metadata__"]["meta"])


def approach_text(approach) -> str:
    if not approach:
        return ""
    return (f" (the final approach to the grasp at {approach['speed']}, holding its target "
            f"{approach.get('refine_steps', 0)} more steps)")


def load_json(path: str):
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError):
        return None


def demo_lengths(demos: str) -> dict | None:
    if not os.path.isdir(demos):
        return None
    metas = [episode_meta(os.path.join(demos, f)) for f in sorted(os.listdir(demos)) if f.endswith(".safetensors")]
    if not metas:
        return None
    steps = np.array([m["num_steps"] for m in metas])
    first = np.array([m["extra"].get("first_success_step") or m["num_steps"] for m in metas])
    failed = os.path.join(demos, "failed.jsonl")
    # Seeds without a demo: collectors side by side (table1 --jobs) may both try a seed, and
    # the planner is not deterministic (a seed one collector failed another one solved).
    written = {int(m["seed"]) for m in metas}
    n_failed = len({json.loads(line)["seed"] for line in open(failed) if line.strip()} - written) \
        if os.path.exists(failed) else 0
    return {
        "episodes": len(metas), "seeds": [int(metas[0]["seed"]), int(metas[-1]["seed"])],
        "seeds_skipped": n_failed,
        "source": metas[0].get("source"), "lift": metas[0]["extra"].get("scripted_lift"),
        "speed": metas[0]["extra"].get("planner_speed"), "settle": metas[0]["extra"].get("settle_steps"),
        "approach": metas[0]["extra"].get("planner_approach"),
        "steps": {"mean": round(float(steps.mean()), 1), "min": int(steps.min()), "max": int(steps.max()),
                  "p10": int(np.percentile(steps, 10)), "p50": int(np.percentile(steps, 50)),
                  "p90": int(np.percentile(steps, 90))},
        "first_success": {"mean": round(float(first.mean()), 1), "min": int(first.min()), "max": int(first.max())},
        "within_100": int((steps <= 100).sum()),
        "_steps": steps.tolist(),
    }


def eval_of(data: str, name: str) -> dict | None:
    d = os.path.join(data, "eval", name, "episodes")
    if not os.path.isdir(d):
        return None
    eps = [load_json(os.path.join(d, f)) for f in sorted(os.listdir(d)) if f.endswith(".json")]
    eps = [e for e in eps if e]
    if not eps:
        return None
    n, k = len(eps), sum(e["success"] for e in eps)
    k100 = sum(e["success"] and e["steps"] <= 100 for e in eps)
    lo, hi = wilson_interval(k, n)
    lo100, hi100 = wilson_interval(k100, n)
    over = [x for e in eps for x in [e.get("client_overhead_us", {}).get("p50")] if x is not None]
    return {
        "episodes": n, "successes": k, "success_rate": round(k / n, 4), "wilson95": [round(lo, 4), round(hi, 4)],
        "successes_at_100": k100, "success_rate_at_100": round(k100 / n, 4),
        "wilson95_at_100": [round(lo100, 4), round(hi100, 4)],
        "errors": sum(e["error"] is not None for e in eps),
        "seeds": [eps[0]["seed"], eps[-1]["seed"]], "max_steps": eps[0]["max_steps"],
        "steps_mean": round(float(np.mean([e["steps"] for e in eps])), 1),
        "client_overhead_p50_us_median": round(float(np.median(over)), 1) if over else None,
        "_episodes": [{k2: e[k2] for k2 in ("seed", "success", "steps", "max_steps", "error", "error_kind",
                                             "model_runs", "sim_steps_per_s", "wall_seconds")} for e in eps],
    }


def run_settings(args: dict) -> str:
    """The arguments of a policy run that differ between configurations, in one line."""
    if "window" not in args or "augment" not in args:
        return ""
    dims = args.get("policy") or {}
    train = args.get("train", {})
    parts = [f"{args.get('demos')} demos", f"batch {args['batch']} x window {args['window']}",
             f"lr {train.get('lr')}", f"augment p {args['augment'].get('probability')}",
             f"dropout {dims.get('dropout', 'preset')}", f"drop_path {dims.get('drop_path', 'preset')}"]
    flags = ("head_proprio", "head_track_norm", "spatial_token_norm", "head_plan", "head_plan_summary",
             "head_plan_height", "head_plan_without_change", "head_linear", "oracle_tracks")
    parts += [k for k in flags if args.get(k)]
    if args.get("head_plan_noise"):
        parts.append(f"head_plan_noise {args['head_plan_noise']}")
    return ", ".join(parts)


def training_of(folder: str) -> dict | None:
    try:  # `training/latest` names the newest snapshot folder
        with open(os.path.join(folder, "training", "latest")) as f:
            snap = f.read().strip()
    except OSError:
        return None
    state = load_json(os.path.join(folder, "training", snap, "state.json"))
    if state is None:
        return None
    hist = state.get("history", {})
    val = hist.get("val", [])
    train = hist.get("train", [])
    last_val = val[-1] if val else None
    sps = [p["samples_per_s"] for p in train if p.get("samples_per_s")]
    return {
        "settings": run_settings(state.get("args", {})),
        "step": state.get("step"), "seconds": round(state.get("elapsed_s", 0.0)),
        "samples_per_s_median": round(float(np.median(sps)), 1) if sps else None,
        "final_val": {"step": last_val["step"], "loss": last_val["loss"], **dict(last_val["parts"])} if last_val else None,
        "done": os.path.exists(os.path.join(folder, "done.json")),
    }


def plot_success(path: str, rows: list) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.4), dpi=110)
    names = [r[1] for r in rows]
    x = np.arange(len(rows))
    for i, (key, _label, res) in enumerate(rows):
        if res is not None:
            rate = res["success_rate"]
            lo, hi = res["wilson95"]
            ax.bar(i - 0.18, rate, 0.36, color="tab:blue", label="samtm (this repo)" if i == 0 else None)
            ax.errorbar(i - 0.18, rate, yerr=[[rate - lo], [hi - rate]], color="k", capsize=4)
        if key in PAPER:
            ax.bar(i + 0.18, PAPER[key], 0.36, color="tab:gray", label="paper (Table 1)" if i == 0 else None)
    ax.set_xticks(x, names, fontsize=8)
    ax.set_ylim(0, 1)
    ax.set_ylabel("success rate (Wilson 95 %)")
    ax.set_title("PullCubeTool-v1, 5 action-labelled demos + 250 videos")
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    tmp = path + ".tmp.png"
    fig.savefig(tmp)
    os.replace(tmp, path)


def plot_efficiency(path: str, runs: list) -> None:
    """Success against the number of action-labelled demos, one line per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.4), dpi=110)
    for i, (method, label) in enumerate(METHODS):
        pts = sorted((demos_of(k), r) for k, r in runs if k.rstrip("0123456789") == method)
        if not pts:
            continue
        x = np.array([d for d, _ in pts], float) * (1 + 0.03 * (i - 1))  # side by side
        y = np.array([r["success_rate"] for _, r in pts])
        err = np.array([[r["success_rate"] - r["wilson95"][0], r["wilson95"][1] - r["success_rate"]] for _, r in pts]).T
        ax.errorbar(x, y, yerr=err, marker="o", capsize=3, label=label)
    for i, (method, _) in enumerate(METHODS):
        ax.plot([5], [PAPER[method]], marker="*", ms=9, ls="none", color=f"C{i}",
                label="paper, 5 demos" if i == 0 else None)
    ax.set_xscale("log")
    ticks = sorted({demos_of(k) for k, _ in runs})
    ax.set_xticks(ticks, [str(t) for t in ticks])
    ax.minorticks_off()
    ax.set_xlabel("action-labelled demos (planners: all 250 videos)")
    ax.set_ylabel("success rate (Wilson 95 %)")
    ax.set_ylim(0, 1)
    ax.set_title("PullCubeTool-v1: success against demos (stars: the paper)", fontsize=9)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    tmp = path + ".tmp.png"
    fig.savefig(tmp)
    os.replace(tmp, path)


def plot_lengths(path: str, steps: list) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 2.8), dpi=110)
    ax.hist(steps, bins=30, color="tab:blue")
    ax.axvline(100, color="r", ls="--", label="registered limit (100)")
    ax.set_xlabel("demonstration length (env steps)")
    ax.set_ylabel("demos")
    ax.legend(fontsize=8)
    fig.tight_layout()
    tmp = path + ".tmp.png"
    fig.savefig(tmp)
    os.replace(tmp, path)


def seed_pool(data: str) -> dict:
    """Per method, the evaluations of its policy seeds (`eval/<method>` is seed 0,
    `eval/<method>-seed<N>` the others, from `table1 --policy-seeds`) and their pooled rate;
    methods with one seed are left out."""
    pooled = {}
    for key, _ in METHODS:
        runs, seed = [], 1
        first = eval_of(data, key)
        if first is not None:
            runs.append((0, first))
        while os.path.isdir(os.path.join(data, "eval", f"{key}-seed{seed}")):
            res = eval_of(data, f"{key}-seed{seed}")
            if res is not None:
                runs.append((seed, res))
            seed += 1
        if len(runs) < 2:
            continue
        n = sum(r["episodes"] for _, r in runs)
        k = sum(r["successes"] for _, r in runs)
        lo, hi = wilson_interval(k, n)
        pooled[key] = {"seeds": {s: f"{r['successes']}/{r['episodes']}" for s, r in runs},
                       "episodes": n, "successes": k, "success_rate": round(k / n, 4),
                       "wilson95": [round(lo, 4), round(hi, 4)]}
    return pooled


def fmt_rate(res: dict | None, at100: bool = False) -> str:
    if res is None:
        return "not run"
    if at100:
        lo, hi = res["wilson95_at_100"]
        return f"{res['successes_at_100']}/{res['episodes']} = {res['success_rate_at_100']:.3f} [{lo:.2f}, {hi:.2f}]"
    lo, hi = res["wilson95"]
    return f"{res['successes']}/{res['episodes']} = {res['success_rate']:.3f} [{lo:.2f}, {hi:.2f}]"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--horizon", type=int, default=150)
    args = p.parse_args(argv)
    data, out = os.path.abspath(args.data), os.path.abspath(args.out)
    SANITY = sanity_runs(data)
    os.makedirs(os.path.join(out, "episodes"), exist_ok=True)

    lengths = demo_lengths(os.path.join(data, "demos"))
    replay = load_json(os.path.join(data, "replay", "done.json"))
    evals = {name: eval_of(data, name) for name, _ in METHODS + SANITY}
    train = {name: training_of(os.path.join(data, "policies", name)) for name, _ in METHODS + SANITY}
    planners = {v: training_of(os.path.join(data, "planners", v)) for v in ("samtm", "atm")}

    strips = set()  # the rollout strips of this folder's evaluations (not an older run's in `out`)
    for name, res in evals.items():
        if res is None:
            continue
        with open(os.path.join(out, "episodes", f"{name}.json"), "w") as f:
            json.dump(res["_episodes"], f, indent=1)
        for kind in ("success", "failure"):
            src = os.path.join(data, "eval", name, f"rollout_{kind}.png")
            dst = f"rollout_{name}_{kind}.png"
            if os.path.exists(src):
                shutil.copyfile(src, os.path.join(out, dst))
                strips.add(dst)
            elif os.path.exists(os.path.join(out, dst)):
                os.remove(os.path.join(out, dst))  # e.g. a success strip from a run that had one
    for group, kind, names in (("policies", "policy", [n for n, _ in METHODS + SANITY]),
                               ("planners", "planner", ["samtm", "atm"])):
        for name in names:
            src = os.path.join(data, group, name, "loss.png")
            if os.path.exists(src):
                shutil.copyfile(src, os.path.join(out, f"loss_{kind}_{name}.png"))
    if lengths:
        plot_lengths(os.path.join(out, "demo_lengths.png"), lengths["_steps"])
    rows = [(k, label, evals[k]) for k, label in METHODS]
    if any(r[2] for r in rows):
        plot_success(os.path.join(out, "success.png"), rows)
    curve = [(k, evals[k]) for k, _ in METHODS + SANITY if evals[k]]
    if len({demos_of(k) for k, _ in curve}) > 1:
        plot_efficiency(os.path.join(out, "success_vs_demos.png"), curve)

    pooled = seed_pool(data)
    summary = {
        "policy_seeds": pooled or None,
        "demos": {k: v for k, v in (lengths or {}).items() if not k.startswith("_")} or None,
        "replay": replay, "planners": planners, "policies": train,
        "evaluation": {k: ({a: b for a, b in v.items() if not a.startswith("_")} if v else None) for k, v in evals.items()},
        "horizon": args.horizon, "paper": PAPER,
    }
    with open(os.path.join(out, "results.json"), "w") as f:
        json.dump(summary, f, indent=2)

    md = ["# Table 1 on PullCubeTool-v1: BC, ATM and SAMTM", "",
          "Generated by `integrations/maniskill/table1_results.py` from the experiment folder of",
          "`integrations/maniskill/table1 --data DIR`; see [protocol.md](protocol.md) for the protocol and",
          "the commands. Success = the simulator's `success` at any step up to the horizon.", "",
          f"| method | success @ {args.horizon} steps [Wilson 95 %] | success @ 100 steps | paper |",
          "|---|---|---|---|"]
    for key, label in METHODS:
        md.append(f"| {label} | {fmt_rate(evals[key])} | {fmt_rate(evals[key], True)} | {PAPER[key]:.3f} |")
    if pooled:
        most = max(len(v["seeds"]) for v in pooled.values())
        md += ["", "## Policy seeds", "",
               "The same methods trained again with other training seeds (`table1 --policy-seeds`), each "
               "evaluated on the same episodes; pooled over the seeds (the interval treats the episodes as "
               "independent):", "",
               "| method | " + " | ".join(f"seed {s}" for s in range(most)) + " | pooled [Wilson 95 %] |",
               "|---|" + "---|" * (most + 1)]
        for key, label in METHODS:
            if key in pooled:
                v = pooled[key]
                cells = [v["seeds"].get(s, "") for s in range(most)]
                lo, hi = v["wilson95"]
                md.append(f"| {label} | " + " | ".join(cells) +
                          f" | {v['successes']}/{v['episodes']} = {v['success_rate']:.3f} [{lo:.2f}, {hi:.2f}] |")
    md += ["", "## Sanity ladder", ""]
    if replay:
        ok = replay.get("replay_success", replay.get("replay_ok"))
        close = replay.get("replay_success_within_10mm", replay.get("replay_ok"))
        md.append(f"1. Stored actions replayed open-loop from the same seed in a fresh env: {ok} of "
                  f"{replay['demos']} demos succeed ({100 * ok / max(1, replay['demos']):.1f} %; goal >= 95 %), "
                  f"{close} of them with the whole TCP path within 10 mm of the recording "
                  "(the rest drift by up to a few cm: PhysX contact is not bit-reproducible between "
                  "a reset env and one whose state was set).")
    else:
        md.append("1. Replay check: not run.")
    for key, label in SANITY:
        md.append(f"2. {label}: {fmt_rate(evals[key])} (horizon {args.horizon}).")
    for v in ("samtm", "atm"):
        t = planners[v]
        if t and t["final_val"]:
            fv = t["final_val"]
            md.append(f"3. Planner {v}: trained to step {t['step']}; validation at step {fv['step']}: track MSE {fv.get('track_mse', float('nan')):.5f} "
                      f"vs points-stand-still {fv.get('still_track_mse', float('nan')):.5f} "
                      f"(moving points: {fv.get('moving_track_mse', float('nan')):.5f} vs "
                      f"{fv.get('moving_still_track_mse', float('nan')):.5f}).")
        else:
            md.append(f"3. Planner {v}: not trained yet.")
    if lengths:
        s = lengths["steps"]
        if lengths.get("source") == "samtm-scripted":
            how = (f"{lengths['episodes']} successful scripted demos (`scripted.py`; seeds {lengths['seeds'][0]}-"
                   f"{lengths['seeds'][1]}, {lengths['seeds_skipped']} seeds skipped: the controller stopped at an "
                   f"unreachable waypoint), lift {lengths['lift']} m, ")
        else:
            how = (f"{lengths['episodes']} successful demos (seeds {lengths['seeds'][0]}-{lengths['seeds'][1]}, "
                   f"{lengths['seeds_skipped']} seeds skipped by the planner), planner speed {lengths['speed']}"
                   f"{approach_text(lengths.get('approach'))}, ")
        md += ["", "## Demonstrations", "",
               how + f"cut {lengths['settle']} steps after the first success: length mean {s['mean']}, "
               f"min {s['min']}, p10 {s['p10']}, median {s['p50']}, p90 {s['p90']}, max {s['max']}; "
               f"{lengths['within_100']} of {lengths['episodes']} within the registered 100 steps. "
               f"Horizon for every method: {args.horizon} steps (<= 2 x the mean length).", "",
               "![demo lengths](demo_lengths.png)"]
    md += ["", "## Training", "", "| run | steps | seconds | samples/s (median) | settings | final validation |",
           "|---|---|---|---|---|---|"]
    for name, t in [(f"planner {k}", v) for k, v in planners.items()] + [(f"policy {k}", v) for k, v in train.items()]:
        if t is None:
            continue
        fv = t["final_val"] or {}
        # The per-dimension figures stay in results.json; the table keeps the summary ones.
        parts = ", ".join(f"{k} {v:.4g}" for k, v in fv.items() if k != "step" and "_dim" not in k)
        md.append(f"| {name} | {t['step']} | {t['seconds']} | {t['samples_per_s_median']} | {t.get('settings', '')} | {parts} |")
    if os.path.exists(os.path.join(out, "success.png")):
        md += ["", "![success per method](success.png)"]
    if os.path.exists(os.path.join(out, "success_vs_demos.png")):
        md += ["", "Success against the number of action-labelled demos (the sanity runs and the table; "
               "their training steps are in the table above):", "", "![success against demos](success_vs_demos.png)"]
    for key, _ in METHODS + SANITY:
        for kind in ("success", "failure"):
            f = f"rollout_{key}_{kind}.png"
            if f in strips:
                md += ["", f"{key}, a {kind}:", "", f"![{key} {kind}]({f})"]
    if os.path.exists(os.path.join(out, "findings.md")):
        md += ["", "Findings and what was tried: [findings.md](findings.md)."]
    with open(os.path.join(out, "results.md"), "w") as f:
        f.write("\n".join(md) + "\n")
    print(os.path.join(out, "results.md"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
