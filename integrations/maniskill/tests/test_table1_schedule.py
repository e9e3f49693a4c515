"""The Table 1 driver's scheduler: stage order, --jobs side by side, --until and --only."""
import os
import sys
import threading
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import table1  # noqa: E402


def stages(events, done_folder=None):
    lock = threading.Lock()

    def stage(name, seconds=0.05):
        def fn():
            with lock:
                events.append(("start", name))
            time.sleep(seconds)
            with lock:
                events.append(("end", name))
        return fn

    return [
        ("collect", done_folder, stage("collect"), []),
        ("bc50", None, stage("bc50", 1.0), ["collect"]),  # longer than planner + policy
        ("eval-bc50", None, stage("eval-bc50"), ["bc50"]),
        ("planner", None, stage("planner", 0.1), ["collect"]),
        ("policy", None, stage("policy", 0.1), ["planner"]),
        ("results", None, stage("results"), []),
    ]


def test_one_job_runs_the_list_in_order():
    events = []
    table1.schedule(stages(events), 1, None, None)
    starts = [n for kind, n in events if kind == "start"]
    assert starts == ["collect", "bc50", "eval-bc50", "planner", "policy", "results"]
    # Never two at once.
    assert all(events[i][0] == "start" and events[i + 1] == ("end", events[i][1])
               for i in range(0, len(events), 2))


def test_two_jobs_overlap_independent_stages_and_respect_needs():
    events = []
    table1.schedule(stages(events), 2, None, None)
    pos = {e: i for i, e in enumerate(events)}
    # The planner and its policy run while bc50 trains.
    assert pos[("start", "planner")] < pos[("end", "bc50")]
    assert pos[("start", "policy")] < pos[("end", "bc50")]
    # Needs: nothing starts before what it needs has ended; results after everything.
    assert pos[("start", "bc50")] > pos[("end", "collect")]
    assert pos[("start", "eval-bc50")] > pos[("end", "bc50")]
    assert pos[("start", "policy")] > pos[("end", "planner")]
    assert pos[("start", "results")] == max(pos[e] for e in pos if e[0] == "end" and e[1] != "results") + 1


def test_until_and_only_and_done_stages(tmp_path):
    events = []
    table1.schedule(stages(events), 2, "eval-bc50", None)
    assert [n for k, n in events if k == "start"] == ["collect", "bc50", "eval-bc50"]
    events.clear()
    table1.schedule(stages(events), 1, None, "policy")
    assert events == [("start", "policy"), ("end", "policy")]
    # A stage whose folder has done.json is skipped and counts as met.
    table1.mark_done(str(tmp_path), {})
    events.clear()
    table1.schedule(stages(events, str(tmp_path)), 1, "bc50", None)
    assert events == [("start", "bc50"), ("end", "bc50")]


def test_no_policy_regularise_trains_without_dropout_and_augmentation(tmp_path, monkeypatch):
    import json

    planner = tmp_path / "planners" / "samtm"
    planner.mkdir(parents=True)
    (planner / "config.json").write_text(json.dumps({"policy": {"window": 10, "dropout": 0.1, "drop_path": 0.1}}))
    calls = []
    monkeypatch.setattr(table1, "run", lambda cmd, log_path=None, env=None: calls.append(cmd))

    def policy_cmd(*flags):
        exp = table1.Experiment(table1.parser().parse_args(["--data", str(tmp_path), *flags]))
        exp.policy("samtm50", "samtm", 50, 100, 3)
        cmd = calls.pop()
        with open(cmd[cmd.index("--dims") + 1]) as f:
            return cmd, json.load(f)

    cmd, dims = policy_cmd()
    assert "--no-augment" not in cmd and (dims["dropout"], dims["drop_path"]) == (0.1, 0.1)
    cmd, dims = policy_cmd("--no-policy-regularise")
    assert "--no-augment" in cmd and (dims["dropout"], dims["drop_path"]) == (0.0, 0.0)
    assert dims["window"] == table1.parser().parse_args(["--data", "x"]).policy_window


def test_sanity_stages_follow_the_sanity_demo_count_and_steps(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(table1, "run", lambda cmd, log_path=None, env=None: calls.append(cmd))
    monkeypatch.setattr(table1.Experiment, "policy_dims", lambda self, planner: "dims.json")
    args = table1.parser().parse_args(["--data", str(tmp_path), "--sanity-demos", "245", "--sanity-steps",
                                       "6000", "--sanity-val-episodes", "5", "--policy-steps", "3000"])
    stages = {name: fn for name, _, fn, _ in table1.Experiment(args).stages()}
    assert {"bc245", "eval-bc245", "samtm245", "eval-samtm245"} <= set(stages) and "bc50" not in stages

    def flags(stage):
        stages[stage]()
        cmd = calls.pop()
        return {k: cmd[cmd.index(k) + 1] for k in ("--demos", "--steps", "--val-episodes")}

    assert flags("bc245") == {"--demos": "245", "--steps": "6000", "--val-episodes": "5"}
    assert flags("samtm") == {"--demos": "5", "--steps": "3000", "--val-episodes": "3"}


def test_results_name_the_settings_of_a_policy_run():
    import table1_results

    args = {"demos": 5, "batch": 16, "window": 2, "augment": {"probability": 0.0},
            "policy": {"dropout": 0.0, "drop_path": 0.0}, "train": {"lr": 0.002},
            "head_proprio": True, "head_track_norm": False, "oracle_tracks": True,
            "head_plan_without_change": True}
    line = table1_results.run_settings(args)
    assert "head_plan_without_change" in line
    assert line.startswith("5 demos, batch 16 x window 2, lr 0.002, augment p 0.0, dropout 0.0")
    assert "head_proprio" in line and "oracle_tracks" in line and "head_track_norm" not in line
    assert "head_plan_noise" not in line
    assert "head_plan_noise 0.3" in table1_results.run_settings({**args, "head_plan_noise": 0.3})
    assert table1_results.run_settings({"batch": 32}) == ""  # a planner run


def test_results_report_every_run_named_after_its_demo_count(tmp_path):
    import table1_results

    for name in ("samtm245", "bc50", "samtm", "bc245", "samtm245nd", "atm10"):
        (tmp_path / "policies" / name).mkdir(parents=True)
    runs = table1_results.sanity_runs(str(tmp_path))
    assert [n for n, _ in runs] == ["atm10", "bc50", "bc245", "samtm245"]
    assert dict(runs)["samtm245"] == "SAMTM, 245 demos"
    assert [table1_results.demos_of(n) for n in ("bc", "samtm245")] == [5, 245]


def test_results_show_only_the_rollout_strips_of_this_folder(tmp_path):
    """A success strip left in the results folder by an earlier run (which had a success) is
    neither shown nor kept beside this run's 0/1."""
    import json

    import table1_results

    data, out = tmp_path / "data", tmp_path / "out"
    ep_dir = data / "eval" / "samtm" / "episodes"
    ep_dir.mkdir(parents=True)
    episode = {"seed": 100000, "success": False, "steps": 150, "max_steps": 150, "error": None, "error_kind": None,
               "model_runs": 150, "sim_steps_per_s": 6.0, "wall_seconds": 25.0}
    (ep_dir / "0.json").write_text(json.dumps(episode))
    (data / "eval" / "samtm" / "rollout_failure.png").write_bytes(b"png")
    out.mkdir()
    (out / "rollout_samtm_success.png").write_bytes(b"old")
    assert table1_results.main(["--data", str(data), "--out", str(out)]) == 0
    md = (out / "results.md").read_text()
    assert "rollout_samtm_failure.png" in md
    assert "rollout_samtm_success.png" not in md
    assert not (out / "rollout_samtm_success.png").exists()


def test_skipped_stages_do_not_run_and_their_dependents_are_refused():
    events = []
    table1.schedule(stages(events), 2, None, None, skip=("bc50", "eval-bc50"))
    starts = {n for kind, n in events if kind == "start"}
    assert starts == {"collect", "planner", "policy", "results"}
    events = []
    try:
        table1.schedule(stages(events), 1, None, None, skip=("planner",))
    except SystemExit as e:
        assert "policy" in str(e)
    else:
        raise AssertionError("policy ran without its planner")


def test_plan_noise_reaches_the_plan_heads_and_not_bc(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(table1, "run", lambda cmd, log_path=None, env=None: calls.append(cmd))
    monkeypatch.setattr(table1.Experiment, "policy_dims", lambda self, planner: "dims.json")
    args = table1.parser().parse_args(["--data", str(tmp_path), "--head-plan", "--head-plan-noise", "0.3"])
    exp = table1.Experiment(args)
    exp.policy("samtm", "samtm", 5, 100, 3)
    samtm = calls.pop()
    assert samtm[samtm.index("--head-plan-noise") + 1] == "0.3"
    exp.policy("bc", "bc", 5, 100, 3)
    assert "--head-plan-noise" not in calls.pop()


def test_policy_seeds_add_trained_and_evaluated_seeds_per_method(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(table1, "run", lambda cmd, log_path=None, env=None: calls.append(cmd))
    monkeypatch.setattr(table1.Experiment, "policy_dims", lambda self, planner: "dims.json")
    args = table1.parser().parse_args(["--data", str(tmp_path), "--policy-seeds", "3"])
    stages = {name: (fn, needs) for name, _, fn, needs in table1.Experiment(args).stages()}
    for variant in ("samtm", "atm", "bc"):
        for seed in (1, 2):
            assert f"eval-{variant}-seed{seed}" in stages
            fn, needs = stages[f"{variant}-seed{seed}"]
            fn()
            cmd = calls.pop()
            assert cmd[cmd.index("--seed") + 1] == str(seed)
            assert cmd[cmd.index("--out") + 1].endswith(f"{variant}-seed{seed}")
    assert "samtm-seed3" not in stages
    stages["samtm"][0]()
    assert "--seed" not in calls.pop()  # seed 0 is the table's own run
    one = table1.parser().parse_args(["--data", str(tmp_path)])
    assert not any("seed" in s[0] for s in table1.Experiment(one).stages())


def test_results_pool_the_policy_seeds(tmp_path):
    import json

    import table1_results

    def episodes(name, successes, n=4):
        d = tmp_path / "eval" / name / "episodes"
        d.mkdir(parents=True)
        for i in range(n):
            (d / f"seed{100000 + i}.json").write_text(json.dumps(
                {"seed": 100000 + i, "success": i < successes, "steps": 80 if i < successes else 150,
                 "max_steps": 150, "error": None, "error_kind": None, "model_runs": 1,
                 "sim_steps_per_s": 10.0, "wall_seconds": 1.0}))

    episodes("samtm", 1)
    episodes("samtm-seed1", 2)
    episodes("samtm-seed2", 0)
    episodes("atm", 0)  # one seed: no pooled row
    pooled = table1_results.seed_pool(str(tmp_path))
    assert set(pooled) == {"samtm"}
    assert pooled["samtm"]["seeds"] == {0: "1/4", 1: "2/4", 2: "0/4"}
    assert (pooled["samtm"]["successes"], pooled["samtm"]["episodes"]) == (3, 12)
    lo, hi = pooled["samtm"]["wilson95"]
    assert 0 < lo < 0.25 < hi < 1


def test_curve_stages_train_each_method_on_n_demos_with_the_tables_settings(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(table1, "run", lambda cmd, log_path=None, env=None: calls.append(cmd))
    monkeypatch.setattr(table1.Experiment, "policy_dims", lambda self, planner: "dims.json")
    monkeypatch.setattr(table1.Experiment, "bc_planner_stub", lambda self: "stub")
    args = table1.parser().parse_args(["--data", str(tmp_path), "--curve", "10,25", "--curve-episodes", "20",
                                       "--policy-steps", "3000", "--sanity-steps", "6000"])
    stages = table1.Experiment(args).stages()
    names = [s[0] for s in stages]
    # The plan-head methods for every count first, BC's slow runs after them; results last.
    curve = [n for n in names if n.rstrip("0123456789") in ("samtm", "atm", "bc") and n[-1].isdigit()
             and n not in ("bc50", "samtm50")]
    assert curve == ["samtm10", "atm10", "samtm25", "atm25", "bc10", "bc25"]
    assert names[-1] == "results"
    by = {name: (fn, needs) for name, _, fn, needs in stages}
    assert by["atm25"][1] == ["planner-atm"] and by["bc10"][1] == ["collect"]
    by["atm25"][0]()
    cmd = calls.pop()
    assert {k: cmd[cmd.index(k) + 1] for k in ("--demos", "--steps", "--val-episodes", "--variant")} == \
        {"--demos": "25", "--steps": "3000", "--val-episodes": "3", "--variant": "atm"}
    by["eval-bc10"][0]()
    cmd = calls.pop()
    assert cmd[cmd.index("--episodes") + 1] == "20"


def test_curve_counts_are_checked():
    import argparse

    assert table1.demo_counts("10, 25,50") == [10, 25, 50]
    for bad in ("", "0,5", "10,10", "ten"):
        try:
            table1.demo_counts(bad)
        except argparse.ArgumentTypeError:
            continue
        raise AssertionError(f"accepted {bad!r}")


def test_curve_results_join_the_tables_rows_and_the_curve_runs(tmp_path):
    import json

    import curve_results

    table, data, out = tmp_path / "table", tmp_path / "data", tmp_path / "out"
    (table / "episodes").mkdir(parents=True)
    ep = {"seed": 100000, "success": False, "steps": 150, "max_steps": 150, "error": None, "error_kind": None,
          "model_runs": 150, "sim_steps_per_s": 6.0, "wall_seconds": 25.0}
    (table / "episodes" / "samtm.json").write_text(json.dumps([ep, {**ep, "seed": 100001, "success": True}]))
    for name, wins in (("samtm10", 3), ("bc10", 0)):
        d = data / "eval" / name / "episodes"
        d.mkdir(parents=True)
        for i in range(4):
            (d / f"{i}.json").write_text(json.dumps({**ep, "seed": 100000 + i, "success": i < wins}))
    (data / "eval" / "samtm10x").mkdir()  # not a curve run
    assert curve_results.main(["--data", str(data), "--table", str(table), "--out", str(out)]) == 0
    summary = json.loads((out / "curve.json").read_text())
    assert set(summary) == {"samtm5", "samtm10", "bc10"}
    assert (summary["samtm5"]["successes"], summary["samtm10"]["successes"], summary["bc10"]["successes"]) == (1, 3, 0)
    md = (out / "curve.md").read_text()
    assert "| SAMTM (mask points) | 1/2 " in md and "| ATM (grid points) | not run | not run |" in md
    assert (out / "curve.png").stat().st_size > 0
