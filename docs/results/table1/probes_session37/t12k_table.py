"""Session 37's table: BC, ATM and SAMTM as session 36's (probe G's demos, the capped labels,
the protocol's sampling, three training seeds, the table's episodes 100000-100039, horizon
150), the policies trained 12,000 steps instead of 3,000 (run_table_12k.sh, run_steps.sh).

    T=/work/data/t35g ~/.cache/samtm/venv/bin/python t12k_table.py

Writes t12k_table.md, t12k_table.json, episodes_t12k/RUN.json and t12k_success.png into
docs/results/table1/ (pl_table.py's build); runs not made yet are reported as missing."""
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "../probes_session29"))
import pl_table  # noqa: E402

T = os.environ.get("T", "/work/data/t35g")
ROWS = [  # method (the paper's row), label, runs (training seeds 0, 1, 2)
    ("bc", "BC (tracks zeroed), 12,000 steps", ["bcg12k", "bcg12ks1", "bcg12ks2"]),
    ("atm", "ATM (grid points), 12,000 steps", ["atmg12k", "atmg12ks1", "atmg12ks2"]),
    ("samtm", "SAMTM (mask points; the grid on the wrist view), 12,000 steps",
     ["g12k", "g12ks1", "g12ks2"]),
]
pl_table.build(ROWS, lambda run: (T, run), "t12k",
               "PullCubeTool-v1, 5 demos + 242 pseudo-labelled videos, policies 12,000 steps")
