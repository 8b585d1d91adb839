"""``uav-marl train`` / ``evaluate`` end to end: smoke runs per layout, SIGKILL + resume, clear errors."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from trainers.cli import main as uav_main
from uav_marl.configs import CONFIG_DIR

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--env-config", str(CONFIG_DIR / "easy.yaml"), "--set", "train.num_envs=4",
        "--set", "train.rollout_steps=8", "--set", "train.hidden_sizes=[16]", "--quiet"]


def run_cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "trainers.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


def read_rows(path: Path) -> list[dict]:
    with open(path) as fh:
        return list(csv.DictReader(fh))


@pytest.mark.parametrize("flags, agents", [
    (["--agents", "2"], {"channel_agent", "continuous_agent"}),
    (["--power", "equal"], {"channel_agent", "continuous_agent"}),
    (["--agents", "3"], {"channel_agent", "continuous_agent", "power_agent"}),
])
def test_two_update_smoke_training(tmp_path, flags, agents):
    out = tmp_path / "run"
    proc = run_cli("train", *flags, *TINY, "--steps", "64", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    rows = read_rows(out / "metrics.csv")
    assert [r["update"] for r in rows] == ["1", "2"]
    assert {k.split("/")[1] for k in rows[0] if k.startswith("losses/")} == agents
    assert "charts/success_rate" in rows[0] and "charts/mission_time_s" in rows[0]
    assert (out / "checkpoint.pt").is_file() and (out / "config.yaml").is_file()
    assert any((out / "tb").iterdir())
    payload = torch.load(out / "checkpoint.pt", weights_only=True)
    assert set(payload["agents"]) == agents
    if flags == ["--agents", "2"]:
        png = tmp_path / "traj.png"
        proc = run_cli("evaluate", str(out), "--episodes", "4", "--deterministic", "--render", str(png))
        assert proc.returncode == 0, proc.stderr
        assert png.stat().st_size > 0
        for line in ("greedy: mission time", "planner: mission time", "paired difference (trained - greedy)",
                     "paired difference (trained - planner)", "paired difference (greedy - planner)",
                     "trained / planner"):
            assert line in proc.stdout, line
        report = json.loads((out / "evaluation.json").read_text())
        greedy_minus_planner = report["reference_minus_planner_s"]["greedy"]
        assert greedy_minus_planner["ci95"][0] <= greedy_minus_planner["mean"] <= greedy_minus_planner["ci95"][1]
        assert report["ratio_to_planner"] == report["policy"]["mission_time_s"]["mean"] / \
            report["planner"]["mission_time_s"]["mean"]
        for who in ("policy", "greedy", "planner"):
            summary = report[who]
            assert summary["episodes"] == 4
            assert {"mean", "median", "ci95"} <= set(summary["mission_time_s"])
            assert {"success_rate", "eta", "quality", "energy_j"} <= set(summary)


def test_killed_run_resumes_to_the_uninterrupted_result(tmp_path):
    # The LR schedule and the data curriculum follow the budget spent, which --steps changes here.
    common = [*TINY, "--set", "train.anneal_lr=false", "--set", "train.curriculum_data_fraction=1",
              "--set", "train.checkpoint_every=1", "--seed", "5"]
    killed = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "trainers.cli", "train", *common, "--steps", "10000000",
                             "--out", str(killed)], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            if (killed / "checkpoint.pt").exists() and (killed / "metrics.csv").exists() \
                    and len(read_rows(killed / "metrics.csv")) >= 3:
                break
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    done = int(torch.load(killed / "checkpoint.pt", weights_only=True)["loop"]["update"])
    assert done >= 1
    budget = str((done + 3) * 32)  # three more updates of 4 copies x 8 slots
    proc = run_cli("train", "--resume", "--out", str(killed), "--steps", budget)
    assert proc.returncode == 0, proc.stderr
    whole = tmp_path / "whole"
    proc = run_cli("train", *common, "--steps", budget, "--out", str(whole))
    assert proc.returncode == 0, proc.stderr
    assert (killed / "episodes.csv").read_text() == (whole / "episodes.csv").read_text()
    keep = ("update", "global_step", "episodes", "charts/mission_time_s", "losses/continuous_agent/value_loss")
    assert [[r[k] for k in keep] for r in read_rows(killed / "metrics.csv")] == \
        [[r[k] for k in keep] for r in read_rows(whole / "metrics.csv")]


def _no_traceback(err: str) -> None:
    assert "Traceback" not in err and "torch/" not in err


@pytest.mark.parametrize("damage", ["garbage", "truncated"])
def test_corrupt_checkpoint_gives_a_clear_error(tmp_path, capsys, damage):
    _tiny_run(tmp_path)
    ckpt = tmp_path / "checkpoint.pt"
    data = ckpt.read_bytes()
    ckpt.write_bytes(b"\x00not a checkpoint" * 10 if damage == "garbage" else data[: len(data) // 2])
    assert uav_main(["evaluate", str(tmp_path), "--episodes", "2"]) == 2
    err = capsys.readouterr().err
    assert "checkpoint error: cannot read checkpoint" in err and "corrupt" in err
    _no_traceback(err)
    assert uav_main(["train", "--resume", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "cannot read checkpoint" in err
    _no_traceback(err)


def test_incompatible_checkpoint_gives_a_clear_error(tmp_path, capsys):
    ckpt = tmp_path / "checkpoint.pt"
    torch.save({"format": "something-else", "weights": torch.zeros(2)}, ckpt)
    assert uav_main(["evaluate", str(ckpt)]) == 2
    err = capsys.readouterr().err
    assert "not a uav-marl native checkpoint" in err
    _no_traceback(err)
    assert uav_main(["evaluate", str(tmp_path / "missing")]) == 2
    assert "no such file" in capsys.readouterr().err


def test_resume_without_a_checkpoint_is_an_error(tmp_path, capsys):
    """A mistyped --out with --resume must stop, not start a fresh full run there."""
    missing = tmp_path / "typo"
    with pytest.raises(SystemExit) as exit_info:
        uav_main(["train", "--resume", "--out", str(missing), "--steps", "64"])
    assert exit_info.value.code == 2
    assert f"--resume: no checkpoint.pt in {missing}" in capsys.readouterr().err
    assert not missing.exists()


def test_resume_reads_the_checkpoint_once(tmp_path, monkeypatch, capsys):
    """The CLI reads the checkpoint for the run's configuration and hands it to the loop."""
    import trainers.cli
    import trainers.loop
    from trainers.checkpoint import load_checkpoint

    _tiny_run(tmp_path)
    reads = []

    def counting_load(path):
        reads.append(path)
        return load_checkpoint(path)

    monkeypatch.setattr(trainers.cli, "load_checkpoint", counting_load)
    monkeypatch.setattr(trainers.loop, "load_checkpoint", counting_load)
    assert uav_main(["train", "--resume", "--out", str(tmp_path), "--steps", "16", "--quiet"]) == 0
    assert len(reads) == 1
    assert "resuming" in capsys.readouterr().err


def _tiny_run(out: Path) -> None:
    from trainers.config import TrainConfig
    from trainers.loop import train
    from uav_marl.config import EnvConfig

    train(TrainConfig(num_envs=2, rollout_steps=4, steps=8, episodes=None, hidden_sizes=(8,)),
          EnvConfig(ref_gain_db=-30.0), out_dir=out)


def test_evaluate_does_not_overwrite_an_earlier_evaluation(tmp_path, capsys):
    _tiny_run(tmp_path)
    report = tmp_path / "evaluation.json"
    assert uav_main(["evaluate", str(tmp_path), "--episodes", "2", "--json"]) == 0
    first = report.read_text()
    assert json.loads(first)["episodes"] == 2
    capsys.readouterr()
    assert uav_main(["evaluate", str(tmp_path), "--episodes", "3"]) == 2
    assert capsys.readouterr().err == (f"uav-marl evaluate: {report} exists (an earlier evaluation); pass "
                                       f"--overwrite to replace it or --output FILE.json\n")  # no usage text
    assert report.read_text() == first
    assert uav_main(["evaluate", str(tmp_path), "--episodes", "3", "--overwrite", "--json"]) == 0
    assert json.loads(report.read_text())["episodes"] == 3
    other = tmp_path / "other.json"
    assert uav_main(["evaluate", str(tmp_path), "--episodes", "2", "--output", str(other), "--json"]) == 0
    assert json.loads(other.read_text())["episodes"] == 2


@pytest.mark.parametrize("content", [b"just some text\n", b"x: 1\n" * 50, b""])
def test_a_file_that_is_not_a_checkpoint_gives_one_line(tmp_path, capsys, content):
    path = tmp_path / "model.pt"
    path.write_bytes(content)
    assert uav_main(["evaluate", str(path), "--episodes", "1"]) == 2
    err = capsys.readouterr().err
    assert err.splitlines() == [f"checkpoint error: cannot read checkpoint {path}: not a checkpoint file (torch "
                                f"checkpoints are zip archives; this one is corrupt or another kind of file)"]


@pytest.mark.parametrize("content, message", [
    ("lr: 0.1\n", "unknown TrainConfig key(s): lr"),
    ("gamma: 1.5\n", "gamma: 1.5 is out of range"),
    ("hidden_sizes: 64\n", "hidden_sizes: expected a list"),
    ("env:\n  num_user: 3\n", "unknown EnvConfig key(s): num_user"),
    ("layout: quad\n", "layout: 'quad' is not allowed"),
    ("[1, 2]\n", "must hold a mapping"),
])
def test_bad_config_gives_a_clear_error(tmp_path, capsys, content, message):
    path = tmp_path / "bad.yaml"
    path.write_text(content)
    assert uav_main(["train", "--config", str(path), "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("config error:") and message in err
    _no_traceback(err)
    assert not (tmp_path / "run").exists()


def test_bad_set_and_conflicting_flags(tmp_path, capsys):
    assert uav_main(["train", "--set", "train.num_envs=0", "--out", str(tmp_path / "a")]) == 2
    assert "num_envs: 0 is out of range" in capsys.readouterr().err
    assert uav_main(["train", "--set", "num_channel=2", "--out", str(tmp_path / "b")]) == 2
    assert "unknown EnvConfig key(s): num_channel" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        uav_main(["train", "--agents", "3", "--power", "equal"])
    assert "Equal Power has 2 agents" in capsys.readouterr().err


@pytest.mark.parametrize("flags, layout", [
    (["--agents", "2"], "hybrid"),
    (["--agents", "3"], "triple"),
    (["--power", "equal"], "ep"),
    (["--agents", "2", "--power", "equal"], "ep"),
    (["--layout", "ep"], "ep"),
])
def test_layout_flags(flags, layout):
    from trainers.cli import configs_from_args, train_parser

    parser = train_parser()
    train_config, _ = configs_from_args(parser.parse_args(flags), parser)
    assert train_config.layout == layout
