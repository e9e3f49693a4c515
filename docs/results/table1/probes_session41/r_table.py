"""Session 41's table: BC, ATM and SAMTM on probe Q's demos (pushes in the last 1-3 cm of the
reach, a 4-step hold over the reach point; session 39) with the 245 videos labelled by
`ridge_labels.py --features perspective` (probe R), on Table 1's episodes (seeds
100000-100039, horizon 150), three training seeds each, all on the protocol's sampling.
run_r.sh and run_table_r.sh make the runs.

    T=/work/data/t39q ~/.cache/samtm/venv/bin/python r_table.py

Writes r_table.md, r_table.json, episodes_r/RUN.json and r_success.png into
docs/results/table1/ (pl_table.py's build)."""
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "../probes_session29"))
import pl_table  # noqa: E402

T = os.environ.get("T", "/work/data/t39q")
ROWS = [  # method (the paper's row), label, runs (training seeds 0, 1, 2)
    ("bc", "BC (tracks zeroed)", ["bcr", "bcrs1", "bcrs2"]),
    ("atm", "ATM (grid points)", ["atmr", "atmrs1", "atmrs2"]),
    ("samtm", "SAMTM (mask points; the grid on the wrist view)", ["r", "rs1", "rs2"]),
]
pl_table.build(ROWS, lambda run: (T, run), "r",
               "PullCubeTool-v1, 5 demos + 242 pseudo-labelled videos (perspective labels)")
