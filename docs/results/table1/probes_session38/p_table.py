"""Session 38's table: BC, ATM and SAMTM on probe P's demos (probe G's, with two pushes of
~25-30 mm in the last 1-3 cm of the reach; run_p.sh, run_table_p.sh), on Table 1's episodes
(seeds 100000-100039, horizon 150), three training seeds each, the protocol's sampling (the
reference table on probe G's demos: ../g_table.md).

    T=/work/data/t38p ~/.cache/samtm/venv/bin/python p_table.py

Writes p_table.md, p_table.json, episodes_p/RUN.json and p_success.png into
docs/results/table1/ (pl_table.py's build)."""
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "../probes_session29"))
import pl_table  # noqa: E402

T = os.environ.get("T", "/work/data/t38p")
ROWS = [  # method (the paper's row), label, runs (training seeds 0, 1, 2)
    ("bc", "BC (tracks zeroed), pushed demos", ["bcp", "bcps1", "bcps2"]),
    ("atm", "ATM (grid points), pushed demos", ["atmp", "atmps1", "atmps2"]),
    ("samtm", "SAMTM (mask points; the grid on the wrist view), pushed demos", ["p", "ps1", "ps2"]),
]
pl_table.build(ROWS, lambda run: (T, run), "p",
               "PullCubeTool-v1, 5 demos + 242 pseudo-labelled videos, pushes near the tool")
