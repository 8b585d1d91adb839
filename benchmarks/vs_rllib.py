"""Native trainer vs Ray RLlib PPO, side by side on the same env config, env steps and networks.

    python benchmarks/vs_rllib.py                                   # hybrid, configs/easy.yaml, 102400 steps
    python benchmarks/vs_rllib.py --layout triple --steps 61440 --json results.json
    python benchmarks/vs_rllib.py --env-config configs/default.yaml --num-env-runners 2

Both trainers get one TrainConfig (the defaults with ``RLLIB_BASE_VALUES`` on top, the options RLlib
can honour: MLP channel head, no utility advantage; or ``--set train.KEY=VALUE``; the report prints
its batch layout and networks: separate actor and critic MLPs of ``hidden_sizes`` per agent, torch
on ``torch_threads`` threads) and the same step budget, which both round up to whole updates. Each
runs in its own child process, one after the other, so neither competes with the other and each
peak memory is its own: the child's peak RSS (``ru_maxrss``) and the peak PSS summed over the child
and its descendants (for RLlib: Ray's GCS, raylet and worker processes), sampled from /proc every
0.2 s. Reported per trainer: env steps, wall time of the training loop (and of the set-up before
it: imports, Ray start, algorithm build), env-steps/s over the loop, peak memory, the learning
curve (mean mission time over the last 100 finished episodes, at ten points) and the final mission
time and success rate, both from training (last 100 episodes) and from an evaluation of the final
policies (sampled actions) on the same 100 seeded episodes, next to the greedy baseline. Then the
ratios native / RLlib. With ``--repeats K`` each trainer runs K times (the order alternating) and
the timings are medians, the throughput ratio the median of the K paired ratios: on a shared
machine single runs vary by tens of percent. Needs the ``train`` and ``rllib`` extras.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from uav_marl.config import as_dict
from uav_marl.configs import CONFIG_DIR
from uav_marl.vector import LAYOUTS

ROOT = Path(__file__).resolve().parents[1]
CURVE_POINTS = 10
EVAL_EPISODES = 100


# ---------------------------------------------------------------------------------------------
# Memory: peak PSS of a process and its descendants, from /proc
# ---------------------------------------------------------------------------------------------
def _children_map() -> dict[int, list[int]]:
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                stat = f.read()
        except OSError:
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        children.setdefault(ppid, []).append(int(entry))
    return children


def _pss_kib(pid: int) -> int:
    try:
        with open(f"/proc/{pid}/smaps_rollup") as f:
            for line in f:
                if line.startswith("Pss:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return 0


def tree_pss_mib(root: int) -> float:
    """PSS of ``root`` and all its descendants in MiB (shared pages counted once, proportionally)."""
    children = _children_map()
    total, stack = 0, [root]
    while stack:
        pid = stack.pop()
        total += _pss_kib(pid)
        stack.extend(children.get(pid, []))
    return total / 1024.0


class PeakMemory:
    """Samples :func:`tree_pss_mib` of this process in a daemon thread; ``peak_mib`` is the maximum."""

    def __init__(self, interval_s: float = 0.2) -> None:
        self.interval_s = interval_s
        self.peak_mib = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.peak_mib = max(self.peak_mib, tree_pss_mib(os.getpid()))
            self._stop.wait(self.interval_s)

    def __enter__(self) -> PeakMemory:
        self._thread.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._stop.set()
        self._thread.join()
        self.peak_mib = max(self.peak_mib, tree_pss_mib(os.getpid()))


def max_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


# ---------------------------------------------------------------------------------------------
# Learning curves on a common footing: mean mission time of the last 100 finished episodes
# ---------------------------------------------------------------------------------------------
def curve_points(steps: list[int], values: list[float], points: int = CURVE_POINTS) -> list[list[float]]:
    """About ``points`` evenly spaced (env steps, value) pairs of a per-update curve, last included."""
    if not steps:
        return []
    idx = np.unique(np.linspace(0, len(steps) - 1, min(points, len(steps))).round().astype(int))
    return [[int(steps[i]), float(values[i])] for i in idx]


def native_curve(history: dict[str, np.ndarray], update_steps: list[int]) -> list[list[float]]:
    ends = np.asarray(history["global_step"])
    times = np.asarray(history["mission_time_s"], dtype=np.float64)
    values = []
    for s in update_steps:
        done = times[ends <= s][-100:]
        values.append(float(done.mean()) if done.size else float("nan"))
    return curve_points(update_steps, values)


# ---------------------------------------------------------------------------------------------
# Children: one trainer each
# ---------------------------------------------------------------------------------------------
def _configs(spec: dict) -> tuple[Any, Any]:
    from trainers.config import RLLIB_BASE_VALUES, build_configs

    # Both trainers run the options RLlib can honour (the native-only heads would be refused there).
    train_values = {**RLLIB_BASE_VALUES, **spec["train"], "layout": spec["layout"], "seed": spec["seed"],
                    "steps": spec["steps"], "episodes": None}
    return build_configs(train_values, spec["env"])


def _evaluate(policy: Any, env_config: Any, layout: str) -> dict[str, Any]:
    from uav_marl.evaluation import run_episodes, summarise

    summary = summarise(run_episodes(policy, env_config, layout, EVAL_EPISODES, seed=0))
    return {"mission_time_s": summary["mission_time_s"]["mean"], "success_rate": summary["success_rate"]}


def run_native(spec: dict) -> dict[str, Any]:
    t0 = time.perf_counter()
    import torch

    from trainers.loop import train

    train_config, env_config = _configs(spec)
    setup_s = time.perf_counter() - t0
    with PeakMemory() as mem:
        result = train(train_config, env_config, out_dir=None, progress=False)
    params = sum(p.numel() for learner in result.learners.values()
                 for net in (learner.actor, learner.critic) for p in net.parameters())
    update_steps = [int(u["global_step"]) for u in result.updates]
    times = result.history["mission_time_s"][-100:]
    success = result.history["success"][-100:]
    return {
        "trainer": "native", "env_steps": int(result.global_step), "updates": len(result.updates),
        "episodes": int(len(result.history["mission_time_s"])), "setup_s": setup_s,
        "train_wall_s": float(result.wall_time_s),
        "env_steps_per_s": result.global_step / max(result.wall_time_s, 1e-9),
        "peak_pss_mib": mem.peak_mib, "max_rss_mib": max_rss_mib(), "parameters": int(params),
        "final_train": {"mission_time_s": float(times.mean()), "success_rate": float(success.mean())},
        "final_eval": _evaluate(result.policy(deterministic=False, seed=0), env_config, train_config.layout),
        "curve": native_curve(result.history, update_steps), "torch": torch.__version__,
        "train_config": as_dict(train_config),
    }


def run_rllib(spec: dict) -> dict[str, Any]:
    t0 = time.perf_counter()
    from trainers.rllib import checkpoints, ray_setup, training

    ray_setup.loopback_environment(None)
    import ray

    train_config, env_config = _configs(spec)
    runners = int(spec["num_env_runners"])
    with PeakMemory() as mem, tempfile.TemporaryDirectory() as out:
        ray_setup.init_ray(None, num_cpus=max(os.cpu_count() or 1, runners + 1))
        nodes = ray_setup.node_addresses()
        if nodes != [ray_setup.LOOPBACK]:
            raise RuntimeError(f"Ray advertises {nodes}, expected only {ray_setup.LOOPBACK}")
        setup_s = time.perf_counter() - t0
        try:
            summary = training.train(train_config, env_config, out, num_env_runners=runners, verbose=False)
        finally:
            ray.shutdown()
        history = [json.loads(line) for line in (Path(out) / "metrics.jsonl").read_text().splitlines()]
        policy, _, layout = checkpoints.policy_from_checkpoint(out, deterministic=False, seed=0)
        from ray.rllib.core.rl_module.rl_module import RLModule

        ckpt = Path(out, checkpoints.CHECKPOINT_DIR, *checkpoints.MODULES_SUBDIR)
        params = sum(p.numel() for agent in LAYOUTS[layout]
                     for p in RLModule.from_checkpoint(str(ckpt / agent)).parameters())
        final_eval = _evaluate(policy, env_config, layout)
    final = summary["final"]
    curve = curve_points([m["env_steps"] for m in history],
                         [m.get("mission_time_s", float("nan")) for m in history])
    return {
        "trainer": "rllib", "env_steps": int(final["env_steps"]), "updates": int(summary["iterations"]),
        "episodes": int(final["episodes"]), "setup_s": setup_s + summary["build_s"],
        "train_wall_s": float(summary["train_wall_s"]),
        "env_steps_per_s": final["env_steps"] / max(summary["train_wall_s"], 1e-9),
        "peak_pss_mib": mem.peak_mib, "max_rss_mib": max_rss_mib(), "parameters": int(params),
        "final_train": {"mission_time_s": final.get("mission_time_s", float("nan")),
                        "success_rate": final.get("success_rate", float("nan"))},
        "final_eval": final_eval, "curve": curve, "ray": ray.__version__,
        "num_env_runners": runners, "envs_per_env_runner": summary["envs_per_env_runner"],
        "train_config": as_dict(train_config),
    }


def child_main(kind: str, spec_path: str, out_path: str) -> int:
    spec = json.loads(Path(spec_path).read_text())
    result = run_native(spec) if kind == "native" else run_rllib(spec)
    Path(out_path).write_text(json.dumps(result))
    return 0


# ---------------------------------------------------------------------------------------------
# Parent: both children, then the table
# ---------------------------------------------------------------------------------------------
def run_child(kind: str, spec: dict, timeout_s: float) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        spec_path, out_path = Path(tmp, "spec.json"), Path(tmp, "out.json")
        spec_path.write_text(json.dumps(spec))
        env = dict(os.environ)
        env.pop("RAY_ADDRESS", None)  # never join a cluster from a benchmark
        env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
        proc = subprocess.run([sys.executable, __file__, "--child", kind, str(spec_path), str(out_path)],
                              env=env, cwd=str(ROOT), timeout=timeout_s, capture_output=True, text=True)
        if proc.returncode != 0 or not out_path.exists():
            tail = "\n".join((proc.stdout + proc.stderr).splitlines()[-30:])
            raise RuntimeError(f"{kind} benchmark failed (exit {proc.returncode}):\n{tail}")
        return json.loads(out_path.read_text())


TIMED = ("setup_s", "train_wall_s", "env_steps_per_s", "peak_pss_mib", "max_rss_mib")


def combine(runs: list[dict]) -> dict[str, Any]:
    """One trainer's repeats: the median of each timing (with every repeat's value under
    ``repeats``); the training outcome is the first repeat's (a seeded run repeats it exactly)."""
    out = dict(runs[0])
    for key in TIMED:
        values = [run[key] for run in runs]
        out[key] = float(np.median(values))
        out.setdefault("repeats", {})[key] = values
    out["repeats"]["final_train_mission_time_s"] = [run["final_train"]["mission_time_s"] for run in runs]
    out["repeats"]["final_eval_mission_time_s"] = [run["final_eval"]["mission_time_s"] for run in runs]
    out["identical_outcome"] = all(run["final_train"] == runs[0]["final_train"] for run in runs)
    return out


def format_report(spec: dict, results: dict[str, dict], greedy: dict) -> str:
    n, r = results["native"], results["rllib"]
    rows = [
        ("env steps", f"{n['env_steps']}", f"{r['env_steps']}", ""),
        ("updates / iterations", f"{n['updates']}", f"{r['updates']}", ""),
        ("episodes finished", f"{n['episodes']}", f"{r['episodes']}", ""),
        ("parameters (all agents)", f"{n['parameters']}", f"{r['parameters']}", ""),
        ("set-up s", f"{n['setup_s']:.1f}", f"{r['setup_s']:.1f}", ""),
        ("training wall s", f"{n['train_wall_s']:.1f}", f"{r['train_wall_s']:.1f}",
         f"native {r['train_wall_s'] / n['train_wall_s']:.2f}x shorter"),
        ("env-steps/s", f"{n['env_steps_per_s']:.0f}", f"{r['env_steps_per_s']:.0f}",
         f"native {results['throughput_ratio']['median']:.2f}x higher (repeats "
         f"{results['throughput_ratio']['min']:.2f}-{results['throughput_ratio']['max']:.2f}x)"),
        ("peak PSS MiB (process tree)", f"{n['peak_pss_mib']:.0f}", f"{r['peak_pss_mib']:.0f}",
         f"rllib {r['peak_pss_mib'] / n['peak_pss_mib']:.2f}x more"),
        ("peak RSS MiB (trainer process)", f"{n['max_rss_mib']:.0f}", f"{r['max_rss_mib']:.0f}", ""),
        ("mission time s, last 100 train eps", f"{n['final_train']['mission_time_s']:.2f}",
         f"{r['final_train']['mission_time_s']:.2f}", ""),
        ("success, last 100 train eps", f"{n['final_train']['success_rate']:.0%}",
         f"{r['final_train']['success_rate']:.0%}", ""),
        (f"mission time s, eval {EVAL_EPISODES} eps", f"{n['final_eval']['mission_time_s']:.2f}",
         f"{r['final_eval']['mission_time_s']:.2f}", f"greedy {greedy['mission_time_s']:.2f}"),
        (f"success, eval {EVAL_EPISODES} eps", f"{n['final_eval']['success_rate']:.0%}",
         f"{r['final_eval']['success_rate']:.0%}", f"greedy {greedy['success_rate']:.0%}"),
    ]
    width = max(len(row[0]) for row in rows)
    repeats = len(n.get("repeats", {}).get("env_steps_per_s", [1]))
    tc = n["train_config"]
    if tc != r["train_config"]:
        raise RuntimeError("the two trainers ran with different TrainConfigs")
    lines = [f"layout {spec['layout']}, env {spec['env'] or 'defaults'}, {spec['steps']} env steps, "
             f"seed {spec['seed']}, RLlib env runners {spec['num_env_runners']}; timings: median of {repeats} "
             f"repeat(s); same outcome in every repeat: native {n['identical_outcome']}, "
             f"rllib {r['identical_outcome']}",
             f"TrainConfig: {tc['num_envs']} copies x {tc['rollout_steps']} slots per update, "
             f"{tc['update_epochs']} epochs x {tc['num_minibatches']} minibatches, hidden {tc['hidden_sizes']} "
             f"{tc['activation']}, lr {tc['learning_rate']:g}, torch threads {tc['torch_threads']}",
             f"{'':{width}}  {'native':>10}  {'rllib':>10}  native vs rllib"]
    lines += [f"{a:{width}}  {b:>10}  {c:>10}  {d}" for a, b, c, d in rows]
    lines.append("learning curve (env steps: mission time s, mean of the last 100 episodes)")
    for name in ("native", "rllib"):
        points = ", ".join(f"{int(s)}: {v:.1f}" for s, v in results[name]["curve"])
        lines.append(f"  {name}: {points}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "--child":
        return child_main(*argv[1:4])
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--layout", choices=tuple(LAYOUTS), default="hybrid")
    parser.add_argument("--steps", type=int, default=102400, help="env steps for each trainer (whole updates)")
    parser.add_argument("--env-config", default=str(CONFIG_DIR / "easy.yaml"),
                        help="EnvConfig YAML ('' for the defaults); easy.yaml learns visibly within 100k steps")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="EnvConfig override, or train.KEY=VALUE for a TrainConfig field (repeatable)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--num-env-runners", type=int, default=0, help="RLlib remote env runners")
    parser.add_argument("--repeats", type=int, default=1,
                        help="run each trainer this many times, alternating the order; timings are medians")
    parser.add_argument("--timeout", type=float, default=3000.0, help="seconds allowed to each trainer")
    parser.add_argument("--json", help="write the results here")
    args = parser.parse_args(argv)
    from uav_marl.config import EnvConfig, from_mapping, load_yaml, parse_set_option

    env_values = load_yaml(args.env_config) if args.env_config else {}
    train_values: dict[str, Any] = {}
    for item in args.set:
        key, value = parse_set_option(item)
        if key.startswith("train."):
            train_values[key[len("train."):]] = value
        else:
            env_values[key.removeprefix("env.")] = value
    spec = {"layout": args.layout, "steps": args.steps, "seed": args.seed, "env": env_values,
            "train": train_values, "num_env_runners": args.num_env_runners}
    runs: dict[str, list[dict]] = {"native": [], "rllib": []}
    for repeat in range(args.repeats):
        # Alternate the order, so that a slow spell of a shared machine does not always hit the same trainer.
        for kind in ("native", "rllib") if repeat % 2 == 0 else ("rllib", "native"):
            started = time.perf_counter()
            runs[kind].append(run_child(kind, spec, args.timeout))
            print(f"repeat {repeat + 1}/{args.repeats} {kind}: done in {time.perf_counter() - started:.1f} s, "
                  f"{runs[kind][-1]['env_steps_per_s']:.0f} env-steps/s", file=sys.stderr, flush=True)
    results = {kind: combine(kind_runs) for kind, kind_runs in runs.items()}
    ratios = [n["env_steps_per_s"] / r["env_steps_per_s"] for n, r in zip(runs["native"], runs["rllib"], strict=True)]
    results["throughput_ratio"] = {"median": float(np.median(ratios)), "min": float(min(ratios)),
                                   "max": float(max(ratios)), "per_repeat": ratios}
    from uav_marl.baselines import greedy
    from uav_marl.evaluation import run_episodes, summarise

    env_config = from_mapping(EnvConfig, env_values)
    g = summarise(run_episodes(greedy, env_config, args.layout, EVAL_EPISODES, seed=0))
    greedy_summary = {"mission_time_s": g["mission_time_s"]["mean"], "success_rate": g["success_rate"]}
    print(format_report(spec, results, greedy_summary))
    if args.json:
        machine = {"platform": platform.platform(), "python": platform.python_version(), "cpus": os.cpu_count(),
                   "load_average": os.getloadavg()}
        Path(args.json).write_text(json.dumps({"spec": spec, "machine": machine, "results": results,
                                               "greedy": greedy_summary}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
