"""Diagnosis (off the protocol: it reads the videos' recorded actions): a labels file whose
chosen action dims are the episodes' recorded actions and the others the given labels'.

    hybrid_labels.py LABELS DEMOS OUT DIMS [PHASE]   # DIMS e.g. 0,1,2 (the translation)

PHASE: all (default), reach (the steps before the recorded first close) or after (from it on):
where the recorded dims are put back.

Which label dims cost the heads their grip (session 41): probe R's labels with the recorded
translation put back; if a head on them holds the grip as sanity 2's do, the translation labels
are where the loss is. Written atomically, with LABELS' metadata plus `hybrid_recorded_dims`."""
import os
import sys

import numpy as np

from safetensors import safe_open
from safetensors.numpy import save_file


def main():
    labels, demos, out, dims = sys.argv[1:5]
    phase = sys.argv[5] if len(sys.argv) > 5 else "all"
    if phase not in ("all", "reach", "after"):
        raise SystemExit(f"phase {phase!r}: expected all, reach or after")
    dims = [int(d) for d in dims.split(",")]
    res = {}
    with safe_open(labels, "np") as f:
        meta = dict(f.metadata())
        for k in f.keys():
            lab = f.get_tensor(k).copy()
            with safe_open(os.path.join(demos, k + ".safetensors"), "np") as e:
                rec = e.get_tensor("actions")
            closed = rec[:, 6] < 0
            close = int(np.argmax(closed)) if closed.any() else len(rec)
            rows = {"all": slice(None), "reach": slice(0, close), "after": slice(close, None)}[phase]
            lab[rows, dims] = rec[rows, dims]
            res[k] = lab
    meta["hybrid_recorded_dims"] = ",".join(map(str, dims))
    meta["hybrid_phase"] = phase
    save_file(res, out + ".tmp", metadata=meta)
    os.replace(out + ".tmp", out)
    print(f"wrote {out}: {len(res)} episodes, dims {dims} recorded ({phase})")


if __name__ == "__main__":
    main()
