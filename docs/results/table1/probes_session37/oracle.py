"""Each table run's successes split by whether the scripted expert solves the episode's seed.

    oracle.py ORACLE_DIR RUN_DIR...

ORACLE_DIR: `collect --seed-start 100000 --num 40 --max-seeds 40` with the table's collection
flags, run on the table's own seeds (a solved seed leaves an episode file, a failed one a line
in failed.jsonl); RUN_DIR: an `evaluate --out` folder (episodes/seed*.json).
"""
import glob
import json
import os
import sys


def seeds_solved(oracle):
    files = glob.glob(os.path.join(oracle, "*_seed*.safetensors"))
    return {int(os.path.basename(f).split("_seed")[1].split(".")[0]) for f in files}


def main():
    oracle, runs = sys.argv[1], sys.argv[2:]
    solved = seeds_solved(oracle)
    failed = [json.loads(line) for line in open(os.path.join(oracle, "failed.jsonl"))]
    print(f"expert solves {len(solved)} of {len(solved) + len(failed)} seeds; fails "
          + ", ".join(str(f["seed"]) for f in failed))
    print("run | successes on the expert's solved seeds | on its failed seeds | all")
    for run in runs:
        eps = [json.load(open(f)) for f in glob.glob(os.path.join(run, "episodes", "seed*.json"))]
        on = [e["success"] for e in eps if e["seed"] in solved]
        off = [e["success"] for e in eps if e["seed"] not in solved]
        print(f"{os.path.basename(run.rstrip('/'))} | {sum(on)}/{len(on)} | {sum(off)}/{len(off)}"
              f" | {sum(on) + sum(off)}/{len(eps)}")


if __name__ == "__main__":
    main()
