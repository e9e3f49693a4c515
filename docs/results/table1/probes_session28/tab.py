"""Tabulate session 28's probes: validation, success, reach, and where the episodes fail.

    T=/work/data/t28 python tab.py table-atmbg eval-plbgh /work/data/t27/table-plbg ...

A name is an evaluation folder under $T (or a path); its policy run is the name after the
first '-' ($T/policy-NAME.log, else next to the folder). Per evaluation: success, the median
TCP distance to the grasp point at step 20 (grasp_check.py), then from the traces: the
episodes whose gripper closes, those that close "in the air" (TCP z >= 45 mm; the demos close
at 28 mm) and of them the "stalled" ones (the TCP moved under 1 mm per step over the 4 steps
before the close while the z command was negative: the fingers rest on something), the "good" closes (lower, and within 25 mm in xy of the demos' grasp point: TCP -
tool (+18.9, +0.3) mm), successes after a good close, the good closes' failures that end with
the TCP still >= 100 mm up (hovering with the tool), and success by the scene's lateral offset
|cube y - tool y| at reset. Writes $T/probes.json.
"""
import glob, json, os, re, subprocess, sys
import numpy as np

T = os.environ.get("T", "/work/data/t28")
GRASP_OFFSET = np.array([0.0189, 0.0003])  # demos' mean TCP - tool at the close (grasp_check.py)
BINS = [(0.0, 0.1), (0.1, 0.2), (0.2, 0.4)]


def phases(folder):
    rows = []
    for f in sorted(glob.glob(folder + "/episodes/*.json")):
        d = json.load(open(f)); t = d["trace"]
        p, a = np.array(t["proprio"]), np.array(t["action"])
        tool, cube = np.array(t["actors"]["l_shape_tool"]), np.array(t["actors"]["cube"])
        close = int(np.argmax(a[:, -1] < 0)) if (a[:, -1] < 0).any() else None
        air = good = stalled = False
        if close is not None:
            air = p[close, 2] >= 0.045
            before = max(close - 4, 0)
            stalled = air and close > 0 and abs(p[close, 2] - p[before, 2]) / 4 < 0.001 and a[before:close, 2].mean() < 0
            good = not air and np.linalg.norm(p[close, :2] - tool[0, :2] - GRASP_OFFSET) < 0.025
        rows.append(dict(success=bool(d["success"]), closes=close is not None, air=bool(air), stalled=bool(stalled), good=bool(good),
                         hover=bool(good and not d["success"] and p[-1, 2] >= 0.1),
                         lateral=float(abs(cube[0, 1] - tool[0, 1]))))
    return rows


def main():
    names = sys.argv[1:]
    folders = [n if os.path.isabs(n) else f"{T}/{n}" for n in names]
    g = f"{T}/grasp_probes.json"
    subprocess.run([sys.executable, "/work/main/integrations/maniskill/grasp_check.py", "--demos", "/work/data/t27x/demos",
                    "--num", "20", "--eval", *folders, "--reach-steps", "20", "--json", g],
                   check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    reach = json.load(open(g))["reach"]
    out = []
    print("| run | validation | success | reach at 20 (mm) | closes | in the air | of them stalled | good | successes after a good close | good, then hovering | success by lateral offset 0-100 / 100-200 / 200-400 mm |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name, folder in zip(names, folders):
        s = json.load(open(folder + "/summary.json"))
        run = os.path.basename(folder).split("-", 1)[1]
        logs = [f"{os.path.dirname(folder)}/policy-{run}.log", f"{T}/policy-{run}.log"]
        log = next((open(x).read() for x in logs if os.path.exists(x)), "")
        val = re.findall(r"validation action MSE ([0-9.]+)", log)
        val = float(val[-1]) if val else None
        r20 = reach[folder][0]
        ph = phases(folder)
        count = lambda k: sum(r[k] for r in ph)
        by_offset = []
        for lo, hi in BINS:
            cell = [r for r in ph if lo <= r["lateral"] < hi]
            by_offset.append([sum(r["success"] for r in cell), len(cell)])
        row = dict(run=name, successes=s["successes"], episodes=s["episodes"], validation=val,
                   reach20_mm=1000 * r20["median_dist_m"], slope20_xy=r20["slope_xy"], closes=count("closes"),
                   in_air=count("air"), stalled=count("stalled"), good=count("good"), good_success=sum(r["good"] and r["success"] for r in ph),
                   good_hover=count("hover"), success_by_lateral_offset=by_offset)
        out.append(row)
        v = f"{val:.4f}" if val is not None else ""
        print(f"| {name} | {v} | {s['successes']}/{s['episodes']} | {row['reach20_mm']:.0f} | {row['closes']} | {row['in_air']} | {row['stalled']} | "
              f"{row['good']} | {row['good_success']} | {row['good_hover']} | " + " / ".join(f"{a}/{b}" for a, b in by_offset) + " |")
    json.dump(out, open(f"{T}/probes.json", "w"), indent=1)


if __name__ == "__main__":
    main()
