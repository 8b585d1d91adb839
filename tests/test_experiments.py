"""The figure experiments (trainers/experiments/): quick profiles end to end, resume, specs."""

from __future__ import annotations

import csv
import sys
from pathlib import Path

import numpy as np
import pytest

from trainers.experiments import cli, jobs, runner, spec, store
from uav_marl.config import ConfigError, EnvConfig
from uav_marl.stats import sample_stats


def rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


@pytest.mark.parametrize("name", spec.EXPERIMENTS)
def test_quick_profile_end_to_end(name: str, tmp_path: Path) -> None:
    assert cli.main([name, "--quick", "--out", str(tmp_path), "--no-progress"]) == 0
    out = tmp_path / name
    experiment = spec.load_experiment(name, quick=True)
    runs = rows(out / "runs.csv")
    assert len(runs) == len(jobs.make_jobs(experiment))
    assert len({r["config_hash"] for r in runs}) == len(runs)
    summary = rows(out / "summary.csv")
    assert summary and set(store.SUMMARY_FIELDS) <= set(summary[0])
    methods = {r["method"] for r in summary}
    assert methods == set(experiment.spec.methods)
    for r in summary:
        assert float(r["ci_low"]) <= float(r["mean"]) <= float(r["ci_high"])
    png = (out / "figure.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    if name == "training":
        for method in experiment.spec.methods:
            if method in spec.RL_METHODS:
                assert any(r["metric"] == "train_mission_time_s" and r["method"] == method for r in summary)


def test_resume_reruns_only_missing_jobs(tmp_path: Path) -> None:
    args = ["users", "--quick", "--out", str(tmp_path), "--no-progress"]
    assert cli.main(args) == 0
    runs_path = tmp_path / "users" / "runs.csv"
    first = rows(runs_path)
    removed = next(r for r in first if r["method"] == "greedy")
    kept = [r for r in first if r is not removed]
    # An interrupted sweep: one row missing and a half-written last line.
    with runs_path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=store.RUN_FIELDS)
        writer.writeheader()
        writer.writerows(kept)
        f.write("users,greedy,4,0,deadbeef")
    assert cli.main(args) == 0
    second = rows(runs_path)
    complete = [r for r in second if r.get("finished_at")]
    assert len(complete) == len(first)
    # Kept rows are untouched; only the removed job ran again, and the same job gives the same result.
    assert complete[:len(kept)] == kept
    rerun = complete[-1]
    assert rerun["config_hash"] == removed["config_hash"]
    assert rerun["mission_time_s"] == removed["mission_time_s"]
    # A third run has nothing to do.
    assert cli.main(args) == 0
    assert [r for r in rows(runs_path) if r.get("finished_at")] == complete


def test_parallel_jobs_match_serial(tmp_path: Path) -> None:
    # A learner and a baseline in two spawned worker processes give the rows a serial run gives.
    experiment = spec.load_experiment("datasize", quick=True, methods=["hybrid", "greedy"], sweep_values=[150],
                                    seeds=1)
    serial = runner.run_experiment(experiment, tmp_path / "serial", jobs=1, progress=False)
    parallel = runner.run_experiment(experiment, tmp_path / "parallel", jobs=2, progress=False)
    assert serial["ran"] == parallel["ran"] == 2 and not parallel["failures"]

    def results(root: Path) -> dict[str, tuple[str, str]]:
        return {r["config_hash"]: (r["mission_time_s"], r["eta"]) for r in rows(root / "datasize" / "runs.csv")}

    assert results(tmp_path / "serial") == results(tmp_path / "parallel")


def test_sibling_experiment_runs_are_reused(tmp_path: Path) -> None:
    # Fig. 5b's 100 Mb point is Fig. 4's N = 8 and both specs give the same TrainConfig: the jobs have
    # the same hashes, so the second experiment copies the first's runs.
    users = spec.load_experiment("users", quick=True, methods=["hybrid", "greedy"], sweep_values=[8], seeds=1)
    datasize = spec.load_experiment("datasize", quick=True, methods=["hybrid", "greedy"], sweep_values=[100], seeds=1)
    assert {j.config_hash for j in jobs.make_jobs(users)} == {j.config_hash for j in jobs.make_jobs(datasize)}
    runner.run_experiment(users, tmp_path, progress=False)
    # A folder of another form beside the figures' (the generalisation experiment's) is not a sibling.
    (tmp_path / "generalisation").mkdir()
    (tmp_path / "generalisation" / "runs.csv").write_text("learner,seed,num_users,config_hash\nhybrid,0,8,x\n")
    report = runner.run_experiment(datasize, tmp_path, progress=False)
    assert report["reused"] == 2 and report["ran"] == 0
    copied = rows(tmp_path / "datasize" / "runs.csv")
    assert all(r["experiment"] == "datasize" and r["x"] == "100" for r in copied)  # Fig. 5b's x, not N = 8
    history = next(r["history"] for r in copied if r["method"] == "hybrid")
    assert (tmp_path / "datasize" / history).exists() and "_x100_" in history


def test_the_packaged_specs_share_their_common_points_with_fig_4() -> None:
    # Fig. 5b at 100 Mb, Fig. 5a at lambda = 0.5 and Fig. 6 are Fig. 4 jobs: the time budget counts on it.
    users = {j.config_hash for j in jobs.make_jobs(spec.load_experiment("users"))}
    datasize_100_mb = [j for j in jobs.make_jobs(spec.load_experiment("datasize")) if j.x == 100]
    lambda_half = [j for j in jobs.make_jobs(spec.load_experiment("lambda")) if j.x == 0.5]
    training = jobs.make_jobs(spec.load_experiment("training"))
    for shared in (datasize_100_mb, lambda_half, training):
        learners = {j.method for j in shared} - set(spec.REFERENCE_METHODS)
        assert "hybrid_long" in learners and {j.config_hash for j in shared if j.method in learners} <= users


def test_changed_setting_reruns_only_changed_jobs(tmp_path: Path) -> None:
    base = ["lambda", "--quick", "--out", str(tmp_path), "--no-progress"]
    assert cli.main(base) == 0
    before = len(rows(tmp_path / "lambda" / "runs.csv"))
    assert cli.main([*base, "--seeds", "3"]) == 0
    after = rows(tmp_path / "lambda" / "runs.csv")
    experiment = spec.load_experiment("lambda", quick=True)
    new_seed_jobs = [m for m in experiment.spec.methods if m not in spec.REFERENCE_METHODS]
    assert len(after) == before + sum(len(experiment.method_settings(m)) for m in new_seed_jobs)


def test_spec_schema_rejects_unknown_keys_and_bad_values(tmp_path: Path) -> None:
    path = tmp_path / "users.yaml"
    path.write_text((spec.EXPERIMENT_DIR / "users.yaml").read_text() + "\nbogus: 1\n")
    with pytest.raises(ConfigError, match="bogus"):
        spec.load_experiment(path)
    path.write_text((spec.EXPERIMENT_DIR / "users.yaml").read_text().replace("num_users", "num_user"))
    with pytest.raises(ConfigError, match="num_user"):
        spec.load_experiment(path)
    with pytest.raises(ConfigError, match="seeds"):
        spec.load_experiment("users", seeds=0)
    with pytest.raises(ConfigError, match="methods"):
        spec.load_experiment("users", methods=["greedy", "teleport"])


def test_full_specs_load_with_paper_settings() -> None:
    from trainers.config import TrainConfig

    users = spec.load_experiment("users")
    assert users.spec.sweep_values == (4, 5, 6, 7, 8, 12, 16) and users.spec.seeds >= 5
    assert users.env.data_bits == 100e6 and users.env.quality_weight == 0.5
    budgets = {(j.method, j.x): j.train_episodes for j in jobs.make_jobs(users) if j.method in spec.RL_METHODS}
    assert budgets[("hybrid", 16)] == 5000 and budgets[("hybrid_long", 8)] == TrainConfig().episodes
    assert ("hybrid_long", 16) not in budgets  # long_values: the paper's N only
    long_job = next(j for j in jobs.make_jobs(users) if j.method == "hybrid_long")
    assert long_job.train["layout"] == "hybrid" and long_job.train["episodes"] == TrainConfig().episodes
    datasize = spec.load_experiment("datasize")
    assert datasize.env_at(200).data_bits == 200e6 and datasize.env.num_users == 8
    training = spec.load_experiment("training")
    assert training.spec.train_episodes == 5000 and training.env.num_users == 5
    lam = spec.load_experiment("lambda")
    assert min(lam.spec.sweep_values) == 0 and max(lam.spec.sweep_values) == 1


def test_student_t_interval() -> None:
    s = sample_stats([1.0, 2.0, 3.0])
    assert s["n"] == 3 and s["mean"] == 2.0 and s["std"] == 1.0
    assert s["ci95"] == pytest.approx(4.303 / 3**0.5)
    assert sample_stats([5.0])["ci95"] == 0.0


def test_claim_verdicts_on_synthetic_runs() -> None:
    from trainers.experiments import claims

    experiment = spec.load_experiment("users")
    noise = (-0.5, 0.0, 0.5)

    def runs_for(times: dict[str, dict[int, float]]) -> dict:
        return {(m, float(n)): [{"seed": str(s), "mission_time_s": str(t + d + (0.1 * s if m == "ep" else 0)),
                                 "success_rate": "1.0"} for s, d in enumerate(noise)]
                for m, by_n in times.items() for n, t in by_n.items()}

    # Ns beyond the paper's (12) are reported, not judged: Triple's 30 s there changes no verdict.
    paper_like = runs_for({"hybrid": {n: 30 + n for n in (4, 5, 6, 7, 8, 12)},
                           "ep": {n: 30 + n + (0 if n <= 5 else 5) for n in (4, 5, 6, 7, 8, 12)},
                           "triple": {**{n: 40 + n + (60 if n == 8 else 0) for n in range(4, 9)}, 12: 30},
                           "planner": {n: (30 + n) / 1.04 for n in (4, 5, 6, 7, 8, 12)}})
    verdicts = {c.text: c.verdict for c in claims.users_claims(experiment, paper_like)}
    assert list(verdicts.values())[:4] == ["holds", "holds", "partly", "holds"]
    assert verdicts["Hybrid Action is within 5% of the planner at every N"] == "holds"
    assert verdicts["EP is within 5% of the planner at every N"] == "partly"  # 5 s behind from N = 6
    assert verdicts["Hybrid Action (default budget) is within 5% of the planner at every N"] == "not run"
    ep_best = runs_for({"hybrid": {n: 40 + n for n in range(4, 9)}, "ep": {n: 30 + n for n in range(4, 9)},
                        "triple": {n: 45 + n for n in range(4, 9)}})
    verdicts = [c.verdict for c in claims.users_claims(experiment, ep_best)][:4]
    assert verdicts == ["does not hold", "does not hold", "does not hold", "partly"]


def test_report_says_what_was_not_run(tmp_path: Path) -> None:
    assert cli.main(["report", "--out", str(tmp_path)]) == 0
    text = (tmp_path / "claims.md").read_text()
    from trainers.experiments.claims import evaluate_claims

    claims = evaluate_claims(tmp_path)
    assert len(claims) >= 10 and all(c.verdict == "not run" for c in claims)
    assert text.count("**not run**") == len(claims) and "## Measured points" in text


@pytest.mark.parametrize("damage", ["missing", "truncated"])
def test_a_lost_history_is_one_error_line_naming_it(damage: str, tmp_path: Path, capsys) -> None:
    base = ["training", "--quick", "--out", str(tmp_path), "--no-progress"]
    assert cli.main(base) == 0
    history = tmp_path / "training" / next(r["history"] for r in rows(tmp_path / "training" / "runs.csv")
                                           if r["method"] == "hybrid")  # one that the report reads too
    if damage == "missing":
        history.unlink()
    else:
        history.write_bytes(history.read_bytes()[:40])
    capsys.readouterr()
    for argv in ([*base, "--plot-only"], ["report", "--quick", "--out", str(tmp_path)]):
        assert cli.main(argv) == 2
        err = capsys.readouterr().err
        assert str(history) in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_episode_wall_times_take_the_update_that_counted_each_episode() -> None:
    updates = [{"global_step": 100, "wall_time_s": 1.5}, {"global_step": 200, "wall_time_s": 4.0}]
    # An episode that ends at step 100 is counted by the first update; one at 101..200 by the second.
    wall = jobs.episode_wall_times(np.array([40, 100, 101, 200]), updates)
    assert wall.tolist() == [1.5, 1.5, 4.0, 4.0]


def test_training_curves_time_to_planner(tmp_path: Path) -> None:
    from trainers.experiments import summary

    # Without the data curriculum every episode counts (the next test covers the ramp).
    experiment = spec.load_experiment("training", methods=["hybrid", "planner"], seeds=2, curve_bin_episodes=2,
                                      train={"curriculum_data_fraction": 1.0})
    grouped = {("planner", None): [{"seed": "0", "mission_time_s": "20"}, {"seed": "1", "mission_time_s": "20"}]}
    # Seed 0's bins: 40, 30, 21 (<= 1.05 * 20 from the third bin on); seed 1 never gets there.
    curves = {0: [40, 40, 30, 30, 21, 21], 1: [40, 40, 30, 30, 25, 25]}
    grouped[("hybrid", None)] = []
    for seed, times in curves.items():
        rows = [{"episode": i, "global_step": 10 * (i + 1), "mission_time_s": t, "wall_time_s": 0.5 * (i + 1)}
                for i, t in enumerate(times)]
        store.write_history(tmp_path / f"h{seed}.csv", rows)
        grouped[("hybrid", None)].append({"seed": str(seed), "history": f"h{seed}.csv"})
    rows = summary._curve_rows(experiment, grouped, tmp_path)
    by_metric = {(r["metric"], r["x"]): r for r in rows if r["method"] == "hybrid"}
    assert by_metric[("train_mission_time_s", "6")]["mean"] == pytest.approx(23.0)
    assert by_metric[("train_global_step", "4")]["mean"] == pytest.approx(40.0)  # a bin's last episode
    assert by_metric[("reached_planner_5pct", "")]["mean"] == pytest.approx(0.5)
    assert by_metric[("global_step_to_planner_5pct", "")]["mean"] == pytest.approx(60.0)
    assert by_metric[("wall_time_s_to_planner_5pct", "")]["n"] == 1
    # Within 25% (<= 25 s): seed 0 from its third bin, seed 1 (25 s) too.
    assert by_metric[("reached_planner_25pct", "")]["mean"] == pytest.approx(1.0)
    assert by_metric[("global_step_to_planner_25pct", "")]["mean"] == pytest.approx(60.0)


def test_time_to_planner_counts_only_episodes_after_the_data_curriculum(tmp_path: Path) -> None:
    """Bins of the curriculum's ramp carry less data: a fast mission there is not near the planner."""
    from trainers.experiments import summary

    experiment = spec.load_experiment("training", methods=["hybrid", "planner"], seeds=1, curve_bin_episodes=2,
                                      train_episodes=10, train={"curriculum_data_fraction": 0.5,
                                                                "curriculum_budget_fraction": 0.4})
    assert summary.full_data_episode(experiment, "hybrid") == pytest.approx(4.0)
    grouped = {("planner", None): [{"seed": "0", "mission_time_s": "20"}]}
    times = [15, 15, 18, 18, 30, 30, 21, 21, 40, 40]  # bins 15, 18 (ramp), 30, 21, 40
    rows = [{"episode": i, "global_step": 10 * (i + 1), "mission_time_s": t, "wall_time_s": 0.5 * (i + 1)}
            for i, t in enumerate(times)]
    store.write_history(tmp_path / "h0.csv", rows)
    grouped[("hybrid", None)] = [{"seed": "0", "history": "h0.csv"}]
    by_metric = {(r["metric"], r["x"]): r for r in summary._curve_rows(experiment, grouped, tmp_path)
                 if r["method"] == "hybrid"}
    assert by_metric[("global_step_to_planner_5pct", "")]["mean"] == pytest.approx(80.0)  # the 4th bin, not the 1st


@pytest.mark.parametrize("name", ["users", "datasize", "lambda", "training"])
def test_committed_results_are_matched_by_the_packaged_specs(name):
    """Every row of results/NAME/runs.csv is a job of the packaged spec: a code change that alters
    job hashes (a renamed field, a new default) would orphan the sweep and fail here."""
    runs = Path(__file__).resolve().parents[1] / "results" / name / "runs.csv"
    if not runs.exists():
        pytest.skip(f"{runs} is not in this checkout")
    wanted = {job.config_hash for job in jobs.make_jobs(spec.load_experiment(name))}
    stored = {row["config_hash"] for row in store.read_runs(runs)}
    assert stored, f"{runs} holds no rows"
    assert stored <= wanted, f"{len(stored - wanted)} of {len(stored)} rows of {runs} match no job"


def test_renamed_env_fields_hash_under_their_schema_1_name():
    experiment = spec.load_experiment("users")
    job = jobs.make_jobs(experiment)[0]
    renamed = jobs.Job(**{**{f: getattr(job, f) for f in job.__dataclass_fields__},
                          "env": {**job.env, "placement_seed": job.env["placement_seed"] + 1}})
    assert renamed.config_hash != job.config_hash
    assert set(jobs.HASHED_UNDER_SCHEMA_1_NAME) <= set(job.env)


def test_options_added_since_schema_1_change_the_hash_only_when_used():
    job = next(j for j in jobs.make_jobs(spec.load_experiment("users")) if j.method == "hybrid")
    fields = {f: getattr(job, f) for f in job.__dataclass_fields__}
    schema_1 = jobs.Job(**{**fields, "train": {**job.train, **jobs.ADDED_SINCE_SCHEMA_1}})
    without_added = {k: v for k, v in job.train.items() if k not in jobs.ADDED_SINCE_SCHEMA_1}
    assert jobs.Job(**{**fields, "train": without_added}).config_hash == schema_1.config_hash
    for option, other in (("initial_power", "max"), ("squash_model_scales", True), ("model_scale_log_std_init", -2.0),
                          ("curriculum_data_fraction", 0.5)):
        used = jobs.Job(**{**fields, "train": {**schema_1.train, option: other}})
        assert used.config_hash != schema_1.config_hash, option


def test_execution_options_do_not_change_the_hash():
    job = next(j for j in jobs.make_jobs(spec.load_experiment("users")) if j.method == "hybrid")
    fields = {f: getattr(job, f) for f in job.__dataclass_fields__}
    assert set(jobs.EXECUTION_OPTIONS) <= set(job.train)
    hashes = {jobs.Job(**{**fields, "train": {**job.train, "learner_workers": workers}}).config_hash
              for workers in (0, 1, 3)}
    assert hashes == {job.config_hash}


def test_curriculum_options_hash_only_while_the_curriculum_is_on():
    job = next(j for j in jobs.make_jobs(spec.load_experiment("users")) if j.method == "hybrid")
    fields = {f: getattr(job, f) for f in job.__dataclass_fields__}
    for fraction, same in ((1.0, True), (0.5, False)):
        hashes = {jobs.Job(**{**fields, "train": {**job.train, "curriculum_data_fraction": fraction,
                                                   "curriculum_budget_fraction": share}}).config_hash
                  for share in (0.2, 0.5)}
        assert (len(hashes) == 1) == same, fraction


def test_power_options_do_not_hash_for_a_layout_without_powers():
    """EP has no power entries: its job hash, and its untrained learners, are the same for every
    initial_power; Hybrid's hash is not."""
    torch = pytest.importorskip("torch")
    from trainers.config import TrainConfig
    from trainers.loop import build_learners

    experiment = spec.load_experiment("users")
    for method, same in (("ep", True), ("hybrid", False)):
        job = next(j for j in jobs.make_jobs(experiment) if j.method == method)
        fields = {f: getattr(job, f) for f in job.__dataclass_fields__}
        hashes = {jobs.Job(**{**fields, "train": {**job.train, "initial_power": value}}).config_hash
                  for value in ("mid", "max")}
        assert (len(hashes) == 1) == same, method
    env_config = EnvConfig(num_users=3)
    weights = [build_learners(TrainConfig(layout="ep", initial_power=value), env_config)
               for value in ("mid", "max")]
    for agent, learner in weights[0].items():
        maxed = weights[1][agent].actor.state_dict()
        for name, mid in learner.actor.state_dict().items():
            assert torch.equal(mid, maxed[name]), (agent, name)


@pytest.mark.parametrize("where", ["flag", "RAY_ADDRESS"])
def test_a_ray_cluster_without_ray_is_one_error_naming_the_extra(where, tmp_path, monkeypatch, capsys) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # as if the rllib extra were not installed
    for var in ("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "RAY_USAGE_STATS_ENABLED"):  # set for Ray's import
        monkeypatch.setenv(var, "0")
    argv = ["users", "--quick", "--out", str(tmp_path), "--no-progress"]
    if where == "flag":
        argv += ["--address", "127.0.0.2:6379"]
    else:
        monkeypatch.setenv("RAY_ADDRESS", "127.0.0.2:6379")
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--address 127.0.0.2:6379" in err and "uav-marl[rllib]" in err
    assert not (tmp_path / "users").exists()


@pytest.mark.parametrize(("argv", "message"), [
    (["--address", "auto", "--jobs", "2"], "--jobs runs local processes; with a Ray cluster (auto)"),
    (["--no-ship-package"], "--no-ship-package: only with --address")])
def test_ray_cluster_flags_that_do_not_fit_are_refused(argv, message, tmp_path, monkeypatch, capsys) -> None:
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["users", "--quick", "--out", str(tmp_path), *argv])
    assert exit_info.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "users").exists()


def test_train_at_changes_only_the_paper_budget_learners_at_its_setting(tmp_path: Path) -> None:
    """A train_at entry (here Fig. 5b's 200 Mb) gives hybrid, ep and triple there their own TrainConfig;
    every other job (other data sizes, hybrid_long at 200 Mb, the baselines) keeps the hash it has
    without it, so stored rows stay matched."""
    import yaml

    packaged = yaml.safe_load((spec.EXPERIMENT_DIR / "datasize.yaml").read_text())
    overrides = {"curriculum_data_fraction": 0.375, "curriculum_budget_fraction": 0.5}
    path = tmp_path / "datasize.yaml"

    def jobs_with(train_at: dict) -> list[jobs.Job]:
        path.write_text(yaml.safe_dump({**packaged, "train_at": train_at, "seeds": 1}))
        return jobs.make_jobs(spec.load_experiment(path))

    plain = {(j.method, j.x, j.seed): j.config_hash for j in jobs_with({})}
    changed = set()
    for job in jobs_with({200: overrides}):
        if job.config_hash != plain[(job.method, job.x, job.seed)]:
            changed.add((job.method, job.x))
            assert {key: job.train[key] for key in overrides} == overrides
    assert "hybrid_long" in packaged["methods"]
    assert changed == {(method, 200.0) for method in spec.PAPER_BUDGET_METHODS if method in packaged["methods"]}


def test_train_at_is_validated_and_skips_settings_not_swept(tmp_path: Path) -> None:
    import yaml

    packaged = yaml.safe_load((spec.EXPERIMENT_DIR / "datasize.yaml").read_text())
    path = tmp_path / "datasize.yaml"
    for train_at, message in (({200: {"bogus": 1}}, "train_at: 200: .*bogus"),
                              ({200: {"curriculum_data_fraction": 2.0}}, "train_at: 200: .*curriculum_data_fraction"),
                              ({200: {"seed": 3}}, "train_at: 200: .*seed"),
                              ({200: 0.5}, "train_at: 200: expected a mapping"),
                              ({"big": {}}, "train_at: 'big' is not a sweep value")):
        path.write_text(yaml.safe_dump({**packaged, "train_at": train_at}))
        with pytest.raises(ConfigError, match=message):
            spec.load_experiment(path)
    assert spec.load_experiment("datasize", quick=True).train_at == {}  # the quick profile sweeps 25 and 150 Mb
