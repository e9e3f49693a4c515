"""Session 37's sanity step 2 on probe G's demos: the three methods with the table's recipes
(3,000 steps, seed 0) trained on the recorded actions of 247 of the 250 demos
(run_sanity2_g.sh), beside the table's 5-demo seed-0 runs, on the table's episodes
(100000-100039, horizon 150).

    T=/work/data/t35g ~/.cache/samtm/venv/bin/python sanity2_table.py

Writes s2g_table.md, s2g_table.json, episodes_s2g/RUN.json and s2g_success.png into
docs/results/table1/ (pl_table.py's build)."""
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "../probes_session29"))
import pl_table  # noqa: E402

T = os.environ.get("T", "/work/data/t35g")
ROWS = [  # method (the paper's row), label, runs (training seed 0 only)
    ("bc", "BC (tracks zeroed), 247 demos' recorded actions", ["bcg247"]),
    ("atm", "ATM (grid points), 247 demos' recorded actions", ["atmg247"]),
    ("samtm", "SAMTM (the protocol's sampling), 247 demos' recorded actions", ["g247"]),
]
pl_table.build(ROWS, lambda run: (T, run), "s2g",
               "PullCubeTool-v1, sanity 2: 247 action-labelled demos, seed 0")
