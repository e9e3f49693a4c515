"""Session 37's two tables and session 38's, all on the table's episodes (100000-100039, horizon 150), with
pl_table.py's build (TAG_table.md/.json, episodes_TAG/RUN.json, TAG_success.png into
docs/results/table1/; runs not made yet are reported as missing):
- s2g: sanity step 2 on probe G's demos, each method's table recipe (3,000 steps, seed 0;
  SAMTM seeds 0-2) on the recorded actions of 247 of the 250 demos (run_sanity2_g.sh);
- t12k: session 36's table (probe G's demos, the capped labels, the protocol's sampling, three
  training seeds) with the policies trained 12,000 steps instead of 3,000 (run_table_12k.sh,
  run_steps.sh);
- p (session 38): the table's three rows on probe P's demos (probe G's with two pushes of
  25-30 mm in the last 1-3 cm of the reach; ../probes_session38/run_p.sh, run_table_p.sh).

    ~/.cache/samtm/venv/bin/python tables.py [s2g|t12k|p]

Each table reads its runs from its own data folder (s2g, t12k: /work/data/t35g; p:
/work/data/t38p); T, where set, replaces it for the tables named."""
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "../probes_session29"))
import pl_table  # noqa: E402

G, P = "/work/data/t35g", "/work/data/t38p"
TABLES = {  # tag: (title, data folder, rows of (method, label, runs for training seeds 0, 1, 2))
    "s2g": ("PullCubeTool-v1, sanity 2: 247 action-labelled demos", G, [
        ("bc", "BC (tracks zeroed), 247 demos' recorded actions", ["bcg247"]),
        ("atm", "ATM (grid points), 247 demos' recorded actions", ["atmg247"]),
        ("samtm", "SAMTM (the protocol's sampling), 247 demos' recorded actions",
         ["g247", "g247s1", "g247s2"]),
    ]),
    "t12k": ("PullCubeTool-v1, 5 demos + 242 pseudo-labelled videos, policies 12,000 steps", G, [
        ("bc", "BC (tracks zeroed), 12,000 steps", ["bcg12k", "bcg12ks1", "bcg12ks2"]),
        ("atm", "ATM (grid points), 12,000 steps", ["atmg12k", "atmg12ks1", "atmg12ks2"]),
        ("samtm", "SAMTM (mask points; the grid on the wrist view), 12,000 steps",
         ["g12k", "g12ks1", "g12ks2"]),
    ]),
    "p": ("PullCubeTool-v1, 5 demos + 242 pseudo-labelled videos, pushes near the tool", P, [
        ("bc", "BC (tracks zeroed), pushed demos", ["bcp", "bcps1", "bcps2"]),
        ("atm", "ATM (grid points), pushed demos", ["atmp", "atmps1", "atmps2"]),
        ("samtm", "SAMTM (mask points; the grid on the wrist view), pushed demos", ["p", "ps1", "ps2"]),
    ]),
}
for tag in sys.argv[1:] or TABLES:
    title, data, rows = TABLES[tag]
    data = os.environ.get("T", data)
    pl_table.build(rows, lambda run: (data, run), tag, title)
