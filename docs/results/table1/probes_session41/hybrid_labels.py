"""Diagnosis (off the protocol: it reads the videos' recorded actions): a labels file whose
chosen action dims are the episodes' recorded actions and the others the given labels'.

    hybrid_labels.py LABELS DEMOS OUT DIMS    # DIMS e.g. 0,1,2 (the translation)

Which label dims cost the heads their grip (session 41): probe R's labels with the recorded
translation put back; if a head on them holds the grip as sanity 2's do, the translation labels
are where the loss is. Written atomically, with LABELS' metadata plus `hybrid_recorded_dims`."""
import os
import sys

from safetensors import safe_open
from safetensors.numpy import save_file


def main():
    labels, demos, out, dims = sys.argv[1:5]
    dims = [int(d) for d in dims.split(",")]
    res = {}
    with safe_open(labels, "np") as f:
        meta = dict(f.metadata())
        for k in f.keys():
            lab = f.get_tensor(k).copy()
            with safe_open(os.path.join(demos, k + ".safetensors"), "np") as e:
                rec = e.get_tensor("actions")
            lab[:, dims] = rec[:, dims]
            res[k] = lab
    meta["hybrid_recorded_dims"] = ",".join(map(str, dims))
    save_file(res, out + ".tmp", metadata=meta)
    os.replace(out + ".tmp", out)
    print(f"wrote {out}: {len(res)} episodes, dims {dims} recorded")


if __name__ == "__main__":
    main()
