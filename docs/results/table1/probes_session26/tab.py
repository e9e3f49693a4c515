"""Tabulate session 26's head probes: validation, success on the dev seeds, reach."""
import json, os, re, subprocess, sys
T = os.environ.get("T", "/work/data/t26")
rows = sys.argv[1:]
evals = [f"{T}/eval-{n}" for n in rows if os.path.exists(f"{T}/eval-{n}/summary.json")]
g = f"{T}/grasp_probes.json"
subprocess.run([os.path.expanduser("~/.cache/samtm/venv/bin/python"), "/work/main/integrations/maniskill/grasp_check.py",
                "--demos", "/work/data/t25/demos", "--num", "50", "--eval", *evals, "--reach-steps", "20", "30",
                "--json", g], check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
reach = json.load(open(g))["reach"]
out = []
for n in rows:
    e = f"{T}/eval-{n}"
    if not os.path.exists(e + "/summary.json"):
        continue
    s = json.load(open(e + "/summary.json"))
    log = open(f"{T}/policy-{n}.log").read()
    val = float(re.findall(r"validation action MSE ([0-9.]+)", log)[-1])
    secs = int(re.findall(r"steps in (\d+) s", log)[-1])
    r20, r30 = reach[e]
    out.append(dict(run=n, successes=s["successes"], episodes=s["episodes"], validation=val, train_s=secs,
                    reach20_mm=1000 * r20["median_dist_m"], reach30_mm=1000 * r30["median_dist_m"],
                    slope20_xy=r20["slope_xy"]))
    print(f"| {n} | {val:.4f} | {secs} | {s['successes']}/{s['episodes']} | {1000*r20['median_dist_m']:.0f} / {1000*r30['median_dist_m']:.0f} | {r20['slope_xy'][0]:+.2f} / {r20['slope_xy'][1]:+.2f} |")
json.dump(out, open(f"{T}/probes.json", "w"), indent=1)
