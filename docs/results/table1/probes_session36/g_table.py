"""Session 36's table: BC, ATM and SAMTM on probe G's demos (the grasp 4 cm along the handle;
session 35), on Table 1's episodes (seeds 100000-100039, horizon 150), three training seeds
each, all on the protocol's sampling; SAMTM with mask points on both views (GW, off the
protocol) as a fourth row. run_table_g.sh, ../probes_session35/run_atm_g.sh and run_gwt.sh
make the runs.

    T=/work/data/t35g ~/.cache/samtm/venv/bin/python g_table.py

Writes g_table.md, g_table.json, episodes_g/RUN.json and g_success.png into
docs/results/table1/ (pl_table.py's build)."""
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "../probes_session29"))
import pl_table  # noqa: E402

T = os.environ.get("T", "/work/data/t35g")
ROWS = [  # method (the paper's row), label, runs (training seeds 0, 1, 2)
    ("bc", "BC (tracks zeroed)", ["bcg", "bcgs1", "bcgs2"]),
    ("atm", "ATM (grid points)", ["atmg", "atmgs1", "atmgs2"]),
    ("samtm", "SAMTM (mask points; the grid on the wrist view)", ["g", "gs1", "gs2"]),
    ("samtm", "SAMTM-GW (mask points on both views; off the protocol)", ["gw", "gws1", "gws2"]),
]
pl_table.build(ROWS, lambda run: (T, run), "g",
               "PullCubeTool-v1, 5 demos + 242 pseudo-labelled videos (grasp 4 cm along the handle)")
