"""Benchmark: our loop against the tutorial's, time to solve, staying solved, memory, a profile.

Run it on one core, as the README does:

    taskset -c 0 python tests/benchmark.py

`taskset -c 0` pins this process and every training run it starts to CPU 0; dqn_cartpole.py
itself sets TensorFlow's intra- and inter-op thread pools to one thread. Not a test: pytest
does not collect it, and it takes a few minutes. The profile at the end runs under cProfile,
which slows Python-level calls (the env steps of evaluation and acting) more than the compiled
gradient steps: read its shares as upper bounds for the Python parts.
"""

import argparse
import contextlib
import csv
import io
import os
import random
import re
import subprocess
import sys
import tempfile
import time
from collections import deque
from pathlib import Path
from statistics import median

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

import dqn_cartpole as dqn  # noqa: E402
from dqn_cartpole import keras, layers  # noqa: E402

SOLVED = re.compile(r"solved: .* at episode (\d+), env step (\d+), ([\d.]+) s of training")


def tutorial_loop(steps: int) -> float:
    """The tutorial's way, for comparison: model.predict for every action and twice per
    update, then model.fit on one mini-batch, after every env step. Returns env steps/s."""
    env = dqn.make_env("CartPole-v1")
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


def our_loop(total_steps: int) -> float:
    """Our loop with the tutorial's network and batch size, one gradient step per env step,
    no evaluation: env steps/s between 5,000 steps (compilation done) and the end."""
    default = dqn.Config()
    config = dqn.Config(
        hidden_units=dqn.ARTICLE.hidden_units,
        batch_size=dqn.ARTICLE.batch_size,
        gradient_steps=default.train_every,  # one gradient step per env step
        total_steps=total_steps,
        episodes=10**6,
        eval_every=10**9,
        checkpoint_every=10**6,
        early_stop=False,
    )
    with tempfile.TemporaryDirectory() as tmp:
        rows = dqn.train(config, tmp, tmp, progress=False).rows
    warm = next(r for r in rows if r["env_steps"] >= 5000)
    return (rows[-1]["env_steps"] - warm["env_steps"]) / (rows[-1]["wall_seconds"] - warm["wall_seconds"])


def sampling_vs_update() -> tuple[float, float, float]:
    """Median microseconds to sample 64 of 50,000 transitions and of one gradient step, and the
    seconds of the first call of the update, which compiles it."""
    env = dqn.make_env("CartPole-v1")
    config = dqn.Config()
    memory = dqn.ReplayMemory(50_000, 4, seed=0)
    rng = np.random.default_rng(0)
    for _ in range(50_000):
        memory.store(rng.normal(size=4), rng.integers(2), 1.0, rng.normal(size=4), False)
    times = []
    for _ in range(2000):
        t = time.perf_counter()
        memory.sample(64)
        times.append(time.perf_counter() - t)
    agent = dqn.DQN(env.observation_space, env.action_space, config)
    batches = memory.sample(config.batch_size, batches=config.gradient_steps)
    start = time.perf_counter()
    agent.train(batches, batches.states[0, : config.num_envs])  # the first call compiles
    compile_s = time.perf_counter() - start
    calls = []
    for _ in range(200):
        t = time.perf_counter()
        agent.train(batches, batches.states[0, : config.num_envs])
        calls.append(time.perf_counter() - t)
    return median(times) * 1e6, median(calls) / config.gradient_steps * 1e6, compile_s


def run_training(args: list[str]) -> tuple[str, float | None, int]:
    """Run `dqn_cartpole.py train ARGS`; return its stdout, the seconds from process start to
    its 'solved' line (None if it never solved) and its peak resident memory in KiB."""
    start = time.perf_counter()
    process = subprocess.Popen(
        [sys.executable, str(ROOT / "dqn_cartpole.py"), "train", "--quiet", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    lines, solved_at = [], None
    for line in process.stdout:
        if solved_at is None and line.startswith("solved:"):
            solved_at = time.perf_counter() - start
        lines.append(line)
    _, status, usage = os.wait4(process.pid, 0)
    process.returncode = os.waitstatus_to_exitcode(status)
    if process.returncode != 0:
        raise SystemExit(f"training failed: {' '.join(args)}")
    return "".join(lines), solved_at, usage.ru_maxrss


def evaluations(log: Path) -> list[tuple[int, float]]:
    with open(log, newline="") as f:
        return [(int(r["env_steps"]), float(r["eval_return"])) for r in csv.DictReader(f) if r["eval_return"]]


def profile_default_run() -> tuple[float, list[tuple[str, float]]]:
    """cProfile one default training run (seed 0): seconds in train() and the share of its parts."""
    import cProfile
    import pstats

    parts = [
        ("compiled gradient steps, and the next step's greedy actions (DQN.train)", dqn.DQN.train),
        ("greedy evaluations (run_episodes)", dqn.run_episodes),
        ("acting (select_actions)", dqn.select_actions),
        ("replay sampling", dqn.ReplayMemory.sample),
        ("replay storing", dqn.ReplayMemory.store),
        ("checkpoints", dqn.save_checkpoint),
        ("reward plot", dqn.plot_rewards),
    ]
    profiler = cProfile.Profile()
    with tempfile.TemporaryDirectory() as tmp, contextlib.redirect_stdout(io.StringIO()):  # its own lines
        profiler.runcall(dqn.train, dqn.Config(), tmp, tmp, progress=False)
    stats = pstats.Stats(profiler).stats

    def seconds(function) -> float:  # cumulative time, keyed the way cProfile keys functions
        code = function.__code__
        return stats.get((code.co_filename, code.co_firstlineno, code.co_name), (0, 0, 0, 0.0))[3]

    total = seconds(dqn.train)
    return total, [(label, seconds(function) / total) for label, function in parts]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--stay-steps", type=int, default=30_000)
    parser.add_argument("--tutorial-steps", type=int, default=60)
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per seed; their median is reported")
    args = parser.parse_args()
    cpus = sorted(os.sched_getaffinity(0))
    print(f"CPUs this process may use: {cpus}; TensorFlow threads: intra 1, inter 1")

    sample_us, step_us, compile_s = sampling_vs_update()
    print(
        f"\nsample 64 of 50,000 transitions: {sample_us:.0f} us; one gradient step of the default config "
        f"(batch {dqn.Config().batch_size}, {dqn.Config().gradient_steps} per call): {step_us:.0f} us; "
        f"the first call, which compiles the update: {compile_s:.1f} s"
    )

    ours = our_loop(30_000)
    theirs = tutorial_loop(args.tutorial_steps)
    print("\n| loop (article network and batch 16, 1 gradient step per env step) | env steps/s |")
    print("| --- | ---: |")
    print(f"| tutorial's: predict per action, predict x2 + fit per step | {theirs:.1f} |")
    print(f"| ours: compiled update, {dqn.Config().num_envs} envs per network call | {ours:.0f} |")
    print(f"| ratio | {ours / theirs:.0f}x |")

    results, peak = [], 0
    with tempfile.TemporaryDirectory() as tmp:
        for seed in args.seeds:
            # This machine's timings wander by a second or more from run to run: time each
            # seed several times and keep the medians. A seed must take the same steps each time.
            runs = []
            for repeat in range(args.repeats):
                out = Path(tmp) / f"solve{seed}_{repeat}"
                stdout, from_start, rss = run_training(["--seed", str(seed), "--models-dir", str(out),
                                                        "--plots-dir", str(out)])  # fmt: skip
                peak = max(peak, rss)
                runs.append((SOLVED.search(stdout), from_start))
            steps = {int(match.group(2)) if match else None for match, _ in runs}
            if len(steps) > 1:
                raise SystemExit(f"seed {seed} solved at different env steps in repeated runs: {steps}")
            step = steps.pop()
            if step is None:
                results.append((seed, None, None, None, None, None))
                continue
            from_start = median(seconds for _, seconds in runs)
            training = median(float(match.group(3)) for match, _ in runs)
            out = Path(tmp) / f"solve{seed}_0"
            held = float(np.mean(dqn.play(str(out / "best.keras"), episodes=100, echo=lambda line: None)))
            out = Path(tmp) / f"stay{seed}"
            budget = str(step + args.stay_steps)
            _, _, rss = run_training(["--seed", str(seed), "--no-early-stop", "--total-steps", budget,
                                      "--models-dir", str(out), "--plots-dir", str(out)])  # fmt: skip
            peak = max(peak, rss)
            later = [r for s, r in evaluations(out / "training_log.csv") if s > step]
            stay = sum(r >= 475 for r in later) / len(later)
            results.append((seed, step, from_start, training, (stay, len(later), min(later)), held))

    print(f"\n| seed | env steps to solve | s from process start | s of training | "
          f"later evaluations >= 475 (next {args.stay_steps:,} steps) | lowest later | "
          "best.keras, 100 unseen episodes |")  # fmt: skip
    print("| ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for seed, step, from_start, training, stay, held in results:
        if step is None:
            print(f"| {seed} | not solved | | | | | |")
        else:
            share, count, lowest = stay
            print(f"| {seed} | {step:,} | {from_start:.1f} | {training:.1f} | {share:.0%} of {count} | {lowest:.0f} "
                  f"| {held:.1f} |")  # fmt: skip
    solved = [r for r in results if r[1] is not None]
    if solved:
        print(f"| median | {median(r[1] for r in solved):,.0f} | {median(r[2] for r in solved):.1f} | "
              f"{median(r[3] for r in solved):.1f} | {median(r[4][0] for r in solved):.0%} | | "
              f"{median(r[5] for r in solved):.1f} |")  # fmt: skip
    print(f"\nseconds: the median of {args.repeats} runs of each seed, which took the same env steps every time")
    print(f"solved {len(solved)} of {len(results)} seeds; peak resident memory {peak / 1024:.0f} MiB")

    total, shares = profile_default_run()
    print(f"\ncProfile of one default run (seed 0, early stop): {total:.1f} s in train(), of which")
    for label, share in shares:
        print(f"  {share:4.0%}  {label}")


if __name__ == "__main__":
    main()
