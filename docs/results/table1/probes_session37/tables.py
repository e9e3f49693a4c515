"""Session 37's two tables, both on the table's episodes (100000-100039, horizon 150), with
pl_table.py's build (TAG_table.md/.json, episodes_TAG/RUN.json, TAG_success.png into
docs/results/table1/; runs not made yet are reported as missing):
- s2g: sanity step 2 on probe G's demos, each method's table recipe (3,000 steps, seed 0;
  SAMTM seeds 0-2) on the recorded actions of 247 of the 250 demos (run_sanity2_g.sh);
- t12k: session 36's table (probe G's demos, the capped labels, the protocol's sampling, three
  training seeds) with the policies trained 12,000 steps instead of 3,000 (run_table_12k.sh,
  run_steps.sh).

    T=/work/data/t35g ~/.cache/samtm/venv/bin/python tables.py [s2g|t12k]"""
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "../probes_session29"))
import pl_table  # noqa: E402

T = os.environ.get("T", "/work/data/t35g")
TABLES = {  # tag: (title, rows of (method, label, runs for training seeds 0, 1, 2))
    "s2g": ("PullCubeTool-v1, sanity 2: 247 action-labelled demos", [
        ("bc", "BC (tracks zeroed), 247 demos' recorded actions", ["bcg247"]),
        ("atm", "ATM (grid points), 247 demos' recorded actions", ["atmg247"]),
        ("samtm", "SAMTM (the protocol's sampling), 247 demos' recorded actions",
         ["g247", "g247s1", "g247s2"]),
    ]),
    "t12k": ("PullCubeTool-v1, 5 demos + 242 pseudo-labelled videos, policies 12,000 steps", [
        ("bc", "BC (tracks zeroed), 12,000 steps", ["bcg12k", "bcg12ks1", "bcg12ks2"]),
        ("atm", "ATM (grid points), 12,000 steps", ["atmg12k", "atmg12ks1", "atmg12ks2"]),
        ("samtm", "SAMTM (mask points; the grid on the wrist view), 12,000 steps",
         ["g12k", "g12ks1", "g12ks2"]),
    ]),
}
for tag in sys.argv[1:] or TABLES:
    title, rows = TABLES[tag]
    pl_table.build(rows, lambda run: (T, run), tag, title)
