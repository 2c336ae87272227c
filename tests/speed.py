"""Speed against a peer and against an earlier commit: time to a solved agent, and the whole train command.

Run it on one core (the machine has two; a shared core's timings mean little):

    taskset -c 0 python tests/speed.py                  # both parts, seeds 0-9
    taskset -c 0 python tests/speed.py --part whole     # only the whole command against an earlier commit

Not a test: pytest does not collect it. What it measures, always alternating, seed by seed, so that the
machine's drift hits both sides alike:

1. peers: Stable-Baselines3's DQN with the rl-baselines3-zoo's tuned CartPole-v1 settings against the default
   `train`, seeds 0-9, the same definition of solved on both sides: a greedy 10-episode screen every 1,000 env
   steps, and at a screen >= 475 a greedy 100-episode check on other env seeds (the blocks of eval_seed's
   "screen" and "check" seeds of the run seed, on both sides), solved when the check is >= 475. Time to a
   solved agent is from building the agent to the passed check, evaluations excluded on both sides (and
   imports). SB3 runs in a venv of its own, never in requirements.txt; without it this part says how to make it:

       python3 -m venv ~/.cache/peers-venv
       ~/.cache/peers-venv/bin/pip install torch==2.13.0 stable-baselines3 "gymnasium[classic-control]==1.4.0"

2. whole: the default `train --seed S` from the shell, this script against the one of an earlier commit
   (`--base`, default 5c26236), seeds 0-9, with each command's time split into import, set-up, compile,
   training, evaluation and saving (measured by timers around the script's own functions).
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from statistics import median

ROOT = Path(__file__).resolve().parents[1]
PEERS_PYTHON = Path(os.environ.get("PEERS_PYTHON", Path.home() / ".cache" / "peers-venv" / "bin" / "python"))
THRESHOLD = 475.0
# rl-baselines3-zoo, hyperparams/dqn.yml, CartPole-v1 (n_timesteps 5e4 is the zoo's budget; here BUDGET)
ZOO = dict(learning_rate=2.3e-3, batch_size=64, buffer_size=100_000, learning_starts=1000, gamma=0.99,
           target_update_interval=10, train_freq=256, gradient_steps=128, exploration_fraction=0.16,
           exploration_final_eps=0.04, policy_kwargs=dict(net_arch=[256, 256]))  # fmt: skip
ZOO_STEPS = 50_000


# --------------------------------------------------------------------------------------
# Workers: each runs in a process of its own (SB3's in the peers venv, without TensorFlow) and prints one JSON line.
# --------------------------------------------------------------------------------------
def sb3_worker(seed: int, screen_seeds: list[int], check_seeds: list[int], budget: int) -> dict:
    """SB3 DQN with the zoo's settings, evaluated as `train` evaluates: screen, then check, every 1,000 env steps."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import gymnasium as gym
    import numpy as np
    import torch
    from stable_baselines3 import DQN
    from stable_baselines3.common.callbacks import BaseCallback

    torch.set_num_threads(1)
    screen_envs = [gym.make("CartPole-v1") for _ in screen_seeds]
    check_envs = [gym.make("CartPole-v1") for _ in check_seeds]

    def greedy_mean(model, envs, seeds) -> float:
        states = np.stack([env.reset(seed=s)[0] for env, s in zip(envs, seeds)])
        returns, running = np.zeros(len(envs)), np.ones(len(envs), dtype=bool)
        while running.any():
            actions = model.predict(states, deterministic=True)[0]
            for i in np.flatnonzero(running):
                states[i], reward, terminated, truncated, _ = envs[i].step(int(actions[i]))
                returns[i] += reward
                running[i] = not (terminated or truncated)
        return float(returns.mean())

    class Evaluate(BaseCallback):
        def __init__(self):
            super().__init__()
            self.eval_seconds, self.solved, self.screens, self.checks = 0.0, None, 0, 0

        def _on_step(self) -> bool:
            if self.num_timesteps % 1000:
                return True
            start = time.perf_counter()
            screen = greedy_mean(self.model, screen_envs, screen_seeds)
            self.screens += 1
            if screen >= THRESHOLD:
                self.checks += 1
                if greedy_mean(self.model, check_envs, check_seeds) >= THRESHOLD:
                    self.solved = self.num_timesteps
            self.eval_seconds += time.perf_counter() - start
            return self.solved is None

    started = time.perf_counter()
    model = DQN("MlpPolicy", gym.make("CartPole-v1"), seed=seed, device="cpu", verbose=0, **ZOO)
    callback = Evaluate()
    model.learn(total_timesteps=budget, callback=callback)
    seconds = time.perf_counter() - started - callback.eval_seconds
    return {"solved_step": callback.solved, "seconds": seconds, "eval_seconds": callback.eval_seconds,
            "screens": callback.screens, "checks": callback.checks, "threads": torch.get_num_threads()}  # fmt: skip


def ours_worker(seed: int) -> dict:
    """The default train, in process: seconds from train_and_save's start to the passed check, evaluations excluded."""
    sys.path.insert(0, str(ROOT))
    import dqn_cartpole as dqn

    spent = {"eval": 0.0, "solved_at": None}
    greedy_mean, judge = dqn.RunLog.greedy_mean, dqn.judge

    def timed_greedy_mean(log, *args):
        start = time.perf_counter()
        try:
            return greedy_mean(log, *args)
        finally:
            spent["eval"] += time.perf_counter() - start

    def timed_judge(was, screen, check, threshold, step, *args):
        verdict = judge(was, screen, check, threshold, step, *args)
        if verdict.solved:
            spent["solved_at"] = (step, time.perf_counter() - started - spent["eval"])
        return verdict

    dqn.RunLog.greedy_mean, dqn.judge = timed_greedy_mean, timed_judge
    with tempfile.TemporaryDirectory() as tmp:
        started = time.perf_counter()
        dqn.train_and_save(dqn.Settings(seed=seed), Path(tmp) / "m", Path(tmp) / "p", progress=False)
    step, seconds = spent["solved_at"] or (None, None)
    return {"solved_step": step, "seconds": seconds, "eval_seconds": spent["eval"]}


# The whole command's split: timers around the script's own functions (those of the earlier commit have the same
# names). Each category counts its own time, not that of a timed function called inside it.
SPLIT = """
import importlib.util, json, sys, time
import numpy as np
script, argv, out = sys.argv[1], sys.argv[2:-1], sys.argv[-1]
started = time.perf_counter()
spec = importlib.util.spec_from_file_location("dqn_cartpole", script)
dqn = importlib.util.module_from_spec(spec)
sys.modules["dqn_cartpole"] = dqn
spec.loader.exec_module(dqn)
split = {"after_import": 0.0, "set-up": 0.0, "compile": 0.0, "training": 0.0, "evaluation": 0.0, "saving": 0.0}
stack = []

def timed(category, function):
    def wrapper(*args, **kwargs):
        start = time.perf_counter()
        stack.append(0.0)
        try:
            return function(*args, **kwargs)
        finally:
            elapsed = time.perf_counter() - start
            inner = stack.pop()
            split[category] += elapsed - inner
            if stack:
                stack[-1] += elapsed
    return wrapper

compiled = dqn.compiled
def timed_compiled(function):
    call, seen = compiled(function), set()
    def first_or_not(*arrays):  # XLA compiles a function once per new shape of its arguments
        shapes = tuple(np.shape(a) for a in arrays)
        if shapes in seen:
            return call(*arrays)
        seen.add(shapes)
        return timed("compile", call)(*arrays)
    return first_or_not
dqn.compiled = timed_compiled
dqn.train_and_save = timed("set-up", dqn.train_and_save)  # what is left of it: settings, folders, the log, new_run
dqn.train = timed("training", dqn.train)
dqn.RunLog.greedy_mean = timed("evaluation", dqn.RunLog.greedy_mean)
for name in ("save_checkpoint", "write_log", "plot_rewards", "atomic_write"):
    setattr(dqn, name, timed("saving", getattr(dqn, name)))
imported = time.perf_counter()
code = dqn.main(argv)
split["after_import"] = time.perf_counter() - imported
json.dump(split, open(out, "w"))
sys.exit(code)
"""


def whole_command(script: Path, seed: int, cwd: Path, env: dict | None = None) -> dict:
    """`python SCRIPT train --quiet --seed SEED` as a user runs it; the wall time and its split."""
    out = cwd / "split.json"
    start = time.perf_counter()
    result = subprocess.run([sys.executable, "-c", SPLIT, str(script), "train", "--quiet", "--seed", str(seed),
                             str(out)], cwd=cwd, capture_output=True, text=True, env=env)  # fmt: skip
    wall = time.perf_counter() - start
    if result.returncode != 0:
        raise SystemExit(f"{script} failed on seed {seed}:\n{result.stderr[-2000:]}")
    timed = json.loads(out.read_text())
    after_import = timed.pop("after_import")
    split = {"import": wall - after_import, **timed}  # import: the interpreter's start, the imports, the module
    split["other"] = after_import - sum(timed.values())  # main()'s own: parsing flags, printing
    solved = next((line for line in result.stdout.splitlines() if line.startswith("solved:")), "")
    return {"wall": wall, "split": split, "solved": solved.split(" at episode ")[-1]}


def run_json(command: list[str]) -> dict:
    result = subprocess.run(command, capture_output=True, text=True)
    if result.returncode != 0:
        raise SystemExit(f"{' '.join(command[:3])} failed:\n{result.stderr[-2000:]}")
    return json.loads(result.stdout.strip().splitlines()[-1])


def peers(seeds: list[int], budget: int) -> None:
    if not PEERS_PYTHON.exists():
        print(f"\npeers: skipped, no {PEERS_PYTHON}. Make the venv (PyTorch's CPU wheel and SB3, not in "
              "requirements.txt):\n    python3 -m venv ~/.cache/peers-venv\n    ~/.cache/peers-venv/bin/pip install "
              'torch==2.13.0 stable-baselines3 "gymnasium[classic-control]==1.4.0"')  # fmt: skip
        return
    sys.path.insert(0, str(ROOT))
    from dqn_cartpole import eval_seed  # SB3's screens and checks start from the seeds of the same blocks as ours

    results = {"sb3": {}, "ours": {}}
    for seed in seeds:
        evaluation = [
            json.dumps([eval_seed(seed, use) + i for i in range(n)]) for use, n in (("screen", 10), ("check", 100))
        ]
        results["sb3"][seed] = run_json([str(PEERS_PYTHON), __file__, "--worker", "sb3", "--seed", str(seed),
                                         "--budget", str(budget), *evaluation])  # fmt: skip
        results["ours"][seed] = run_json([sys.executable, __file__, "--worker", "ours", "--seed", str(seed)])
        line = [f"{side} {r[seed]['solved_step']} steps, {r[seed]['seconds']:.1f} s (+{r[seed]['eval_seconds']:.1f} s "
                "evaluating)" for side, r in results.items()]  # fmt: skip
        print(f"  seed {seed}: {'; '.join(line)}", flush=True)
    print(f"\ntime to a solved agent (s; from building the agent to the passed 100-episode check, evaluations "
          f"excluded on both sides), seeds {seeds}, alternately, one core:")  # fmt: skip
    print("| seed | SB3 DQN, zoo settings: env steps | s | ours (default `train`): env steps | s | SB3 / ours |")
    print("| ---: | ---: | ---: | ---: | ---: | ---: |")

    def cells(r):
        return (f"{r['solved_step']:,}", f"{r['seconds']:.1f}") if r["solved_step"] else ("not solved", "")

    for seed in seeds:
        sb3, ours = results["sb3"][seed], results["ours"][seed]
        ratio = f"{sb3['seconds'] / ours['seconds']:.1f}x" if sb3["solved_step"] and ours["solved_step"] else ""
        print(f"| {seed} | {' | '.join(cells(sb3))} | {' | '.join(cells(ours))} | {ratio} |")
    unsolved = {side: sum(r["solved_step"] is None for r in results[side].values()) for side in results}
    # An unsolved seed counts as slower than every solved one (its time is at least the budget's).
    med = {side: median(r["seconds"] if r["solved_step"] else float("inf") for r in results[side].values())
           for side in results}  # fmt: skip
    steps = {side: median(r["solved_step"] or float("inf") for r in results[side].values()) for side in results}
    print(f"| median | {steps['sb3']:,.0f} | {med['sb3']:.1f} | {steps['ours']:,.0f} | {med['ours']:.1f} | "
          f"{med['sb3'] / med['ours']:.1f}x |")  # fmt: skip
    print(f"not solved within the budget: SB3 {unsolved['sb3']} of {len(seeds)} ({budget:,} env steps), ours "
          f"{unsolved['ours']}; median ratio SB3 / ours {med['sb3'] / med['ours']:.2f}x (target >= 5x)")  # fmt: skip


def whole(seeds: list[int], base: str) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        base_script = tmp / f"dqn_cartpole_{base}.py"
        base_script.write_text(subprocess.run(["git", "show", f"{base}:dqn_cartpole.py"], cwd=ROOT, check=True,
                                              capture_output=True, text=True).stdout)  # fmt: skip
        # This script keeps XLA's compiled code on disk (~/.cache/dqn_cartpole): every run but a machine's first
        # finds it. Its third column is the first run's case, every time: DQN_XLA_CACHE=off.
        plain = {k: v for k, v in os.environ.items() if k != "TF_XLA_FLAGS"}
        script, cold = ROOT / "dqn_cartpole.py", plain | {"DQN_XLA_CACHE": "off"}
        sides = {"this script": (script, plain), f"script of {base}": (base_script, plain),
                 "this script, compiling (DQN_XLA_CACHE=off)": (script, cold)}  # fmt: skip
        results = {side: {} for side in sides}
        for seed in seeds:
            for i, (side, (script, env)) in enumerate(sides.items()):  # alternately
                cwd = tmp / f"side{i}_{seed}"
                cwd.mkdir()
                results[side][seed] = whole_command(script, seed, cwd, env)
            print(f"  seed {seed}: " + "; ".join(f"{side} {r[seed]['wall']:.1f} s ({r[seed]['solved']})"
                                                 for side, r in results.items()), flush=True)  # fmt: skip
    print(f"\ndefault `train --seed S`, whole command from the shell (s), seeds {seeds}, alternately, one core:")
    names = list(sides)
    print(f"| seed | {' | '.join(names)} | ratio | ratio, compiling | the same solve (episode, env step) |")
    print("| ---: | ---: | ---: | ---: | ---: | ---: | --- |")
    for seed in seeds:
        new, old, cold = (results[name][seed] for name in names)
        same = all(r["solved"].split(",")[:2] == old["solved"].split(",")[:2] for r in (new, cold))
        print(f"| {seed} | {new['wall']:.1f} | {old['wall']:.1f} | {cold['wall']:.1f} | "
              f"{new['wall'] / old['wall']:.2f} | {cold['wall'] / old['wall']:.2f} | "
              f"{'yes' if same else 'NO: ' + new['solved']} |")  # fmt: skip
    med = {name: median(r["wall"] for r in results[name].values()) for name in names}
    new, old, cold = (med[name] for name in names)
    print(f"| median | {new:.1f} | {old:.1f} | {cold:.1f} | {new / old:.2f} | {cold / old:.2f} | |")
    print(f"this script / {base}: {new / old:.2f}x, compiling every run {cold / old:.2f}x (target <= 0.6x)")
    parts = list(next(iter(results[names[0]].values()))["split"])
    print("\nwhere the whole command's time goes (s, median over the seeds of each part):")
    print(f"| part | {' | '.join(names)} |")
    print("| --- | ---: | ---: | ---: |")
    for part in parts:
        print(f"| {part} | " + " | ".join(f"{median(r['split'][part] for r in results[name].values()):.2f}"
                                          for name in names) + " |")  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--part", choices=("peers", "whole", "both"), default="both")
    parser.add_argument("--seeds", type=int, nargs="+", default=list(range(10)))
    parser.add_argument("--base", default="5c26236", help="the commit whose script the whole command is compared with")
    parser.add_argument("--budget", type=int, default=ZOO_STEPS, help="SB3's env steps (the zoo's: 50,000)")
    parser.add_argument("--worker", choices=("sb3", "ours"), help=argparse.SUPPRESS)
    parser.add_argument("--seed", type=int, help=argparse.SUPPRESS)
    parser.add_argument("evaluation_seeds", nargs="*", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker == "sb3":
        screen, check = (json.loads(s) for s in args.evaluation_seeds)
        return print(json.dumps(sb3_worker(args.seed, screen, check, args.budget)))
    if args.worker == "ours":
        return print(json.dumps(ours_worker(args.seed)))
    print(f"CPUs this process may use: {sorted(os.sched_getaffinity(0))}")
    if args.part in ("peers", "both"):
        peers(args.seeds, args.budget)
    if args.part in ("whole", "both"):
        whole(args.seeds, args.base)


if __name__ == "__main__":
    main()
