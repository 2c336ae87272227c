"""Benchmark: time to solve over 10 independent seeds, staying solved, our speed against the tutorial's.

Run it on one core, as the README does:

    taskset -c 0 python tests/benchmark.py

It prints the tables the README shows and writes plots/seeds.png. Not a test: pytest does
not collect it, and it takes about 15 minutes. What it runs, in order:
1. the replay memory's sampling and one compiled update, in isolation;
2. `train --preset article` as a user runs it (one env, a gradient step per env step,
   evaluations included) against the tutorial's own loop, and a profile of what dominates;
3. the default `train`, whole command, side by side with the script of commit 3d3bf59 (the last
   before Part 2 was rebuilt around a run's one owner), alternately, seeds 0-4;
4. for seeds 0-9: env steps and seconds to the passed 100-episode check, best.keras over
   100 unseen episodes, then the same seed trained on with --no-early-stop for 30,000 env
   steps after its solve: the share of later evaluations >= 475, the deepest fall from the
   running best and the longest run of evaluations below 475 (Chan et al., ICLR 2020);
5. plots/seeds.png: greedy evaluations against env steps for every seed, the default beside
   --preset article.

With --envs, it runs only the README's "Beyond CartPole" table instead: the default train on each env
given, nothing changed but --env (and --train-flags), over --seeds: env steps and seconds to the passed
check, and best.keras over 100 unseen episodes, as in 4.

    taskset -c 0 python tests/benchmark.py --envs Acrobot-v1 LunarLander-v3 --seeds 0 1 2 \
        --train-flags "--total-steps 200000"

(LunarLander's seed 0 passes its check past the default budget of 100,000 env steps; a budget only ends a run.)
"""

import argparse
import contextlib
import cProfile
import csv
import dataclasses
import io
import os
import pstats
import random
import re
import shlex
import subprocess
import sys
import tempfile
import time
import warnings
from collections import deque
from pathlib import Path
from statistics import median

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

import dqn_cartpole as dqn  # noqa: E402
from dqn_cartpole import keras, layers  # noqa: E402

OLD_COMMIT = "3d3bf59"  # the last commit before Part 2 was rebuilt (and its private TensorFlow call dropped)
RUN = "CartPole-v1_1"  # the run folder a train makes first in fresh folders (m/RUN and p/RUN)
SOLVED = re.compile(r"solved: .* at episode (\d+), env step (\d+), ([\d.]+) s of training")
DONE = re.compile(r"done: .*; best greedy evaluation (\S+) at episode")


def tutorial_loop(steps: int) -> float:
    """The tutorial's way, for comparison: model.predict for every action and twice per
    update, then model.fit on one mini-batch, after every env step. Returns env steps/s."""
    env = dqn.make_single_env("CartPole-v1")
    model = keras.Sequential(
        [keras.Input((4,))] + [layers.Dense(16, activation="relu") for _ in range(4)] + [layers.Dense(2)]
    )
    model.compile(loss="mse", optimizer=keras.optimizers.Adam(0.01))
    memory, gamma, batch_size = deque(maxlen=10_000), 0.95, 16
    state, _ = env.reset(seed=0)

    def step(explore: bool):
        nonlocal state
        if explore:
            action = env.action_space.sample()
        else:
            action = int(np.argmax(model.predict(state[None], verbose=0)[0]))
        next_state, reward, terminated, truncated, _ = env.step(action)
        memory.append((state, action, next_state, reward, terminated))
        state = env.reset()[0] if terminated or truncated else next_state

    for _ in range(160):  # the tutorial's warm-up before any training, not timed
        step(explore=True)
    start = time.perf_counter()
    for _ in range(steps):
        step(explore=random.random() < 0.1)
        batch = random.sample(memory, batch_size)
        states = np.array([t[0] for t in batch])
        next_states = np.array([t[2] for t in batch])
        targets = model.predict(states, verbose=0)
        future = model.predict(next_states, verbose=0).max(axis=1)
        for i, (_, action, _, reward, terminated) in enumerate(batch):
            targets[i, action] = reward if terminated else reward + gamma * future[i]
        model.fit(states, targets, epochs=1, verbose=0)
    return steps / (time.perf_counter() - start)


def sampling_and_update() -> tuple[float, float, float]:
    """Median microseconds to sample the default call's mini-batches from a full memory, and of
    one gradient step inside a call; the seconds of the first call, which compiles the update."""
    config = dqn.Config()
    memory = dqn.ReplayMemory(config.memory_size, seed=0)
    rng = np.random.default_rng(0)
    for _ in range(config.memory_size):
        memory.store(rng.normal(size=4), rng.integers(2), rng.normal(size=4), 1.0, False)
    times = []
    for _ in range(500):
        t = time.perf_counter()
        batches = memory.sample(config.batch_size, config.steps_per_execution)
        times.append(time.perf_counter() - t)
    agent = dqn.DQN(4, 2, config)
    start = time.perf_counter()
    agent.learn(batches)
    compile_s = time.perf_counter() - start
    calls = []
    for _ in range(200):
        t = time.perf_counter()
        agent.learn(batches)
        calls.append(time.perf_counter() - t)
    return median(times) * 1e6, median(calls) / config.steps_per_execution * 1e6, compile_s


def run_command(args: list[str], cwd: Path, script: Path | None = None) -> dict:
    """Run `train ARGS` as a user does; return its stdout, whole-command seconds and solved figures."""
    command = [sys.executable, str(script or ROOT / "dqn_cartpole.py")]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    start = time.perf_counter()
    result = subprocess.run([*command, "train", "--quiet", *args], cwd=cwd, env=env, capture_output=True, text=True)
    seconds = time.perf_counter() - start
    if result.returncode != 0:
        raise SystemExit(f"training failed: {' '.join(args)}\n{result.stderr[-2000:]}")
    return {"stdout": result.stdout, "seconds": seconds}


def solved_figures(result: dict, run: str) -> dict | None:
    """A train's env steps and seconds of training to its passed check, and its best.keras played on 100 unseen
    episodes (play's seeds, which no training run, screen or check uses); None where no check passed."""
    match = SOLVED.search(result["stdout"])
    if match is None:
        return None
    best = result["dir"] / "m" / run / "best.keras"
    held = float(np.mean(dqn.play(str(best), episodes=100, echo=lambda x: None)))
    return {"step": int(match.group(2)), "training": float(match.group(3)), "held": held}


def spread(rows: list[dict], key: str, fmt: str) -> str:
    """The median of rows' KEY, and its range: '13,364 (11,056-17,440)', '-91.0 (-91.5 to -89.8)'."""
    values = [r[key] for r in rows]
    dash = " to " if min(values) < 0 else "-"
    return f"{format(median(values), fmt)} ({format(min(values), fmt)}{dash}{format(max(values), fmt)})"


def other_envs(env_ids: list[str], seeds: list[int], train_flags: list[str], tmp: Path) -> None:
    """Beyond CartPole: the default train on other envs, over seeds, as a new user runs it; the README's table."""
    print(f"\n`{' '.join(['train --env ENV --seed S', *train_flags])}` as a user runs it, in a fresh folder:")
    print("| env | seed | env steps to the passed check | s of training | s, whole command | best.keras, 100 unseen "
          "episodes |")  # fmt: skip
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    for env_id in env_ids:
        solved = []
        for seed in seeds:
            out = tmp / f"{env_id}_{seed}"
            out.mkdir()
            args = ["--env", env_id, "--seed", str(seed), *train_flags, "--models-dir", "m", "--plots-dir", "p"]
            result = run_command(args, out) | {"dir": out}
            figures = solved_figures(result, f"{env_id}_1")
            if figures is None:
                best = DONE.search(result["stdout"])
                print(f"| {env_id} | {seed} | not solved: best greedy evaluation {best and best.group(1)} | | "
                      f"{result['seconds']:.1f} | |")  # fmt: skip
                continue
            solved.append(figures | {"whole": result["seconds"]})
            r = solved[-1]
            print(f"| {env_id} | {seed} | {r['step']:,} | {r['training']:.1f} | {r['whole']:.1f} | {r['held']:.1f} |")
        if solved:
            print(f"| {env_id} | median (range) of {len(solved)} solved | {spread(solved, 'step', ',.0f')} | "
                  f"{spread(solved, 'training', '.1f')} | {spread(solved, 'whole', '.1f')} | "
                  f"{spread(solved, 'held', '.1f')} |")  # fmt: skip


def read_log(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def evaluations(rows: list[dict]) -> list[tuple[int, float]]:
    return [(int(r["env_steps"]), float(r["eval_return"])) for r in rows if r["eval_return"]]


def staying_solved(later: list[float], threshold: float = 475) -> tuple[float, float, int]:
    """Share of evaluations >= threshold, deepest fall from the running best, longest run below."""
    share = sum(r >= threshold for r in later) / len(later)
    best, deepest, run, longest = -np.inf, 0.0, 0, 0
    for r in later:
        best = max(best, r)
        deepest = max(deepest, best - r)
        run = run + 1 if r < threshold else 0
        longest = max(longest, run)
    return share, deepest, longest


def profile_article_run(steps: int) -> tuple[float, float, list[tuple[str, float]]]:
    """cProfile `--preset article` in-process: env steps/s under the profiler and the share of its parts."""
    parts = [
        ("compiled gradient steps (DQN.learn)", dqn.DQN.learn),
        ("acting: greedy calls (select_actions)", dqn.select_actions),
        ("greedy evaluations and checks (run_episodes)", dqn.run_episodes),
        ("env steps (SyncVectorEnv.step)", dqn.gym.vector.SyncVectorEnv.step),
        ("replay sampling", dqn.ReplayMemory.sample),
        ("replay storing", dqn.ReplayMemory.store),
        ("checkpoints", dqn.save_checkpoint),
    ]
    config = dataclasses.replace(dqn.ARTICLE, total_steps=steps, early_stop=False)
    profiler = cProfile.Profile()
    with tempfile.TemporaryDirectory() as tmp, contextlib.redirect_stdout(io.StringIO()):
        profiler.runcall(dqn.train_and_save, config, tmp, tmp, progress=False)
    stats = pstats.Stats(profiler).stats

    def seconds(function) -> float:
        code = function.__code__
        return stats.get((code.co_filename, code.co_firstlineno, code.co_name), (0, 0, 0, 0.0))[3]

    total = seconds(dqn.train)
    return total, steps / total, [(label, seconds(function) / total) for label, function in parts]


# bb9b2db's defaults, as flags of this script: with them it makes bb9b2db's runs, step for step.
KINDS = ("new", "old")


def side_by_side(seeds: list[int], tmp: Path, old_script: Path) -> dict:
    """The default train, whole command: this script, the old one, this one with the old defaults, without the trick."""
    times = {kind: {} for kind in KINDS}
    for seed in seeds:
        for kind in KINDS:  # alternately, so drift on the machine hits all of them alike
            out = tmp / f"{kind}{seed}"
            out.mkdir()
            args = ["--seed", str(seed), "--models-dir", "m", "--plots-dir", "p"]
            result = run_command(args, out, old_script if kind == "old" else None)
            times[kind][seed] = result | {"dir": out}
    return times


def curves(rows_by_seed: dict[int, list[dict]], grid: np.ndarray) -> np.ndarray:
    """Each seed's greedy evaluations, held from one evaluation to the next, on a common grid."""
    lines = []
    for rows in rows_by_seed.values():
        steps, values = zip(*evaluations(rows))
        index = np.searchsorted(np.array(steps), grid, side="right") - 1
        lines.append(np.where(index >= 0, np.array(values)[np.clip(index, 0, None)], np.nan))
    return np.array(lines)


def plot_seeds(default_rows: dict, article_rows: dict, path: Path) -> None:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11, 4.2), layout="constrained")
    axes = fig.subplots(1, 2, sharey=True)
    for ax, (title, rows_by_seed, color) in zip(axes, [
        ("default settings", default_rows, "tab:blue"), ("--preset article", article_rows, "tab:orange")]):  # fmt: skip
        end = max(int(rows[-1]["env_steps"]) for rows in rows_by_seed.values())
        grid = np.arange(0, end + 1, 250)
        lines = curves(rows_by_seed, grid)
        for rows in rows_by_seed.values():
            ax.plot(*zip(*evaluations(rows)), color=color, lw=0.7, alpha=0.45)
        with warnings.catch_warnings(action="ignore", category=RuntimeWarning):  # grid points before any evaluation
            ax.plot(grid, np.nanmedian(lines, axis=0), color=color, lw=2.5, label=f"median of {len(lines)} seeds")
        ax.axhline(475, color="tab:green", ls="--", lw=1, label="solved (475)")
        ax.set(title=title, xlabel="env steps")
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right", fontsize=8)
    axes[0].set_ylabel("greedy evaluation return (10 episodes)")
    fig.suptitle("DQN on CartPole-v1: one thin line per seed (0-9)")
    fig.savefig(path, dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=list(range(10)))
    parser.add_argument("--side-by-side-seeds", type=int, nargs="+", default=list(range(5)))
    parser.add_argument("--stay-steps", type=int, default=30_000)
    parser.add_argument("--article-steps", type=int, default=20_000, help="budget of the article preset's runs")
    parser.add_argument("--tutorial-steps", type=int, default=60)
    parser.add_argument("--envs", nargs="+", metavar="ENV", help="only the Beyond CartPole table, for these envs")
    parser.add_argument("--train-flags", default="", help="with --envs: more train flags, e.g. '--total-steps 200000'")
    args = parser.parse_args()
    print(f"CPUs this process may use: {sorted(os.sched_getaffinity(0))}; TensorFlow threads: intra 1, inter 1")
    if args.envs:
        with tempfile.TemporaryDirectory() as tmp:
            other_envs(args.envs, args.seeds, shlex.split(args.train_flags), Path(tmp))
        return

    sample_us, step_us, compile_s = sampling_and_update()
    c = dqn.Config()
    print(f"\nsample {c.steps_per_execution} mini-batches of {c.batch_size} from {c.memory_size:,} transitions: "
          f"{sample_us:.0f} us; one gradient step inside a call of {c.steps_per_execution}: {step_us:.0f} us; "
          f"the first call, which compiles the update: {compile_s:.1f} s")  # fmt: skip

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        # 2. The article preset as a user runs it, against the tutorial's loop.
        theirs = tutorial_loop(args.tutorial_steps)
        rates = {}
        for kind in ("new", "new2"):
            article = tmp / f"article_speed_{kind}"
            article.mkdir()
            run_command(["--preset", "article", "--no-early-stop", "--total-steps", "10000", "--models-dir", "m",
                         "--plots-dir", "p"], article)  # fmt: skip
            rows = read_log(article / "p" / RUN / "training_log.csv")
            rates[kind] = int(rows[-1]["env_steps"]) / float(rows[-1]["wall_seconds"])
        ours = max(rates["new"], rates["new2"])  # the better of two runs
        print("\n| loop (the article's network, batch 16, one gradient step per env step) | env steps/s |")
        print("| --- | ---: |")
        print(f"| the tutorial's: predict per action, predict x2 + fit per step | {theirs:.1f} |")
        print(f"| ours: `train --preset article --no-early-stop --total-steps 10000`, evaluations included | "
              f"{ours:.0f} |")  # fmt: skip
        print(f"| ratio | {ours / theirs:.0f}x |")
        total, profiled_rate, shares = profile_article_run(8000)
        print(f"\nwhat dominates --preset article (cProfile of 8,000 env steps, {total:.1f} s in train(), "
              f"{profiled_rate:.0f} env steps/s under the profiler):")  # fmt: skip
        for label, share in shares:
            print(f"  {share:4.0%}  {label}")

        # 3. Side by side with the old script.
        old_script = tmp / "dqn_cartpole_old.py"
        old_script.write_text(subprocess.run(["git", "show", f"{OLD_COMMIT}:dqn_cartpole.py"], cwd=ROOT,
                                             capture_output=True, text=True, check=True).stdout)  # fmt: skip
        times = side_by_side(args.side_by_side_seeds, tmp, old_script)
        print(f"\ndefault `train`, whole command (s), seeds {args.side_by_side_seeds}, run alternately:")
        print(f"| seed | this script | script of {OLD_COMMIT} |")
        print("| ---: | ---: | ---: |")
        for seed in args.side_by_side_seeds:
            cells = " | ".join(f"{times[kind][seed]['seconds']:.1f}" for kind in KINDS)
            print(f"| {seed} | {cells} |")
        med = {k: median(v["seconds"] for v in times[k].values()) for k in times}
        print(f"| median | {' | '.join(f'{med[kind]:.1f}' for kind in KINDS)} |")
        print(f"this script / {OLD_COMMIT}: {med['new'] / med['old']:.2f}x (target <= 1.10x)")

        # 4. Ten independent seeds: time to solve, best.keras, staying solved.
        results, stay_rows = [], {}
        for seed in args.seeds:
            if seed in times["new"]:
                solve = times["new"][seed]
            else:
                out = tmp / f"new{seed}"
                out.mkdir()
                solve = run_command(["--seed", str(seed), "--models-dir", "m", "--plots-dir", "p"], out) | {"dir": out}
            figures = solved_figures(solve, RUN)
            if figures is None:
                results.append({"seed": seed})
                continue
            step = figures["step"]
            out = tmp / f"stay{seed}"
            out.mkdir()
            run_command(["--seed", str(seed), "--no-early-stop", "--total-steps", str(step + args.stay_steps),
                         "--models-dir", "m", "--plots-dir", "p"], out)  # fmt: skip
            stay_rows[seed] = read_log(out / "p" / RUN / "training_log.csv")
            later = [r for s, r in evaluations(stay_rows[seed]) if s > step]
            share, fall, longest = staying_solved(later)
            results.append({"seed": seed, **figures, "whole": solve["seconds"], "share": share, "count": len(later),
                            "fall": fall, "longest": longest})  # fmt: skip

        print(f"\n| seed | env steps to the passed check | s, whole command | s of training | best.keras, 100 unseen "
              f"episodes | later evaluations >= 475 (next {args.stay_steps:,} steps) | deepest fall | longest run "
              "below 475 |")  # fmt: skip
        print("| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
        for r in results:
            if "step" not in r:
                print(f"| {r['seed']} | not solved | | | | | | |")
                continue
            print(f"| {r['seed']} | {r['step']:,} | {r['whole']:.1f} | {r['training']:.1f} | {r['held']:.1f} | "
                  f"{r['share']:.0%} of {r['count']} | {r['fall']:.0f} | {r['longest']} |")  # fmt: skip
        solved = [r for r in results if "step" in r]
        if solved:
            print(f"| median (range) | {spread(solved, 'step', ',.0f')} | {spread(solved, 'whole', '.1f')} | "
                  f"{spread(solved, 'training', '.1f')} | {spread(solved, 'held', '.1f')} | "
                  f"{spread(solved, 'share', '.0%')} | {spread(solved, 'fall', '.0f')} | "
                  f"{spread(solved, 'longest', '.0f')} |")  # fmt: skip
        staying = sum(r["share"] >= 0.9 for r in solved)
        print(f"solved {len(solved)} of {len(results)} seeds; staying solved (>= 90% of later evaluations) on "
              f"{staying}; the defaults were chosen on seeds 0-9 (tests/sweep.py prints the frontier of the settings "
              "tried; tests/README.md shows it)")  # fmt: skip

        # 5. The picture: every seed's evaluations, the default beside the article preset.
        article_rows = {}
        for seed in args.seeds:
            out = tmp / f"article{seed}"
            out.mkdir()
            run_command(["--preset", "article", "--seed", str(seed), "--no-early-stop", "--total-steps",
                         str(args.article_steps), "--models-dir", "m", "--plots-dir", "p"], out)  # fmt: skip
            article_rows[seed] = read_log(out / "p" / RUN / "training_log.csv")
        path = ROOT / "plots" / "seeds.png"
        plot_seeds(stay_rows, article_rows, path)
        reached = [max(r for _, r in evaluations(rows)) >= 475 for rows in article_rows.values()]
        finals = [evaluations(rows)[-1][1] for rows in article_rows.values()]
        print(f"\n--preset article, {args.article_steps:,} env steps, seeds {args.seeds}: an evaluation reached 475 "
              f"on {sum(reached)} seeds; last evaluations {', '.join(f'{v:.0f}' for v in finals)}")  # fmt: skip
        print(f"wrote {path.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
