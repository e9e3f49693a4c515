"""Writes a smaller copy of an episode (e.g. the recorded episode shipped with the README demo):
a step range and/or every k-th tracked point. The copy is a valid episode of the same format.

    trim_episode.py SRC DST [--start 0] [--stop T] [--point-stride 1]
"""
from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import samtm_episode as se  # noqa: E402


def trim(src: str, dst: str, start: int = 0, stop: int | None = None, point_stride: int = 1) -> dict:
    meta, tensors = se.read_episode(src)
    t = meta["num_steps"]
    stop = t if stop is None else min(stop, t)
    if not 0 <= start < stop:
        raise SystemExit(f"empty step range {start}:{stop} of {t} steps")
    out = {}
    for name, a in tensors.items():
        if name.endswith("/class"):
            out[name] = a[::point_stride]
        elif name.startswith("tracks/"):
            out[name] = a[start:stop, ::point_stride]
        elif name == "task_embedding":
            out[name] = a
        else:
            out[name] = a[start:stop]
    meta = dict(meta, num_steps=stop - start, success=meta["success"] and stop == t)
    meta["extra"] = dict(meta.get("extra", {}), trimmed_from={"file": os.path.basename(src), "start": start,
                                                              "stop": stop, "point_stride": point_stride})
    se.write_episode(dst, meta, out)
    return meta


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("src")
    p.add_argument("dst")
    p.add_argument("--start", type=int, default=0)
    p.add_argument("--stop", type=int)
    p.add_argument("--point-stride", type=int, default=1)
    a = p.parse_args(argv)
    m = trim(a.src, a.dst, a.start, a.stop, a.point_stride)
    print(f"{a.dst}: {m['num_steps']} steps, {os.path.getsize(a.dst) / 1e6:.1f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
