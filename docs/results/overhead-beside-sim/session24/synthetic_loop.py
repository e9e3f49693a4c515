import json, sys, time, numpy as np, samtm
cfg = json.load(open("assets/checkpoint/config.json"))
rng = np.random.default_rng(0)
size = cfg["image_size"]
images = {v["name"]: rng.integers(0,256,(size,size,3),dtype=np.uint8) for v in cfg["views"]}
seg = {}
for v in cfg["views"]:
    l = np.zeros((size,size),np.uint8); l[10:40,10:40]=1; l[60:90,60:90]=2; l[10:40,70:100]=3; seg[v["name"]]=l
proprio = rng.standard_normal(sum(cfg["policy"]["proprio_dims"])).astype(np.float32)
gap = float(sys.argv[1]) if len(sys.argv) > 1 else 0.0
junk = np.zeros(8_000_000, np.float32)
for anticipate, prewake in ((True, True), (True, False), (False, False)):
  for cls in (samtm.Client, samtm.NativeClient):
    kw = {"anticipate": anticipate} if cls is samtm.NativeClient else {}
    if cls is samtm.Client and not anticipate: continue
    with cls("nt", timeout=10, connect_timeout=30, **kw) as c:
        rows=[]
        for t in range(40):
            if gap:
                t_end = time.perf_counter() + gap
                junk += 1.0  # a stand-in for the simulator: 32 MB touched
                while time.perf_counter() < t_end: pass
            if prewake and t > 0: c.prewake()
            r = c.step(images, seg, proprio, episode_start=(t==0), seed=7)
            cu = r.client_us
            tot = r.timings_us["total"]
            nrt = cu.get("native_round_trip", cu["wait"])
            rows.append((r.latency_us - tot, cu["prepare"], cu["wait"] - nrt, nrt - tot, cu["parse"]))
        a = np.median(np.array(rows[2:]), axis=0)
        print(f"{cls.__name__:13s} anticipate={anticipate!s:5s} prewake={prewake!s:5s} overhead {a[0]:6.0f}  prepare {a[1]:5.0f}  ctypes {a[2]:5.0f}  transport {a[3]:5.0f}  parse {a[4]:5.0f}")
