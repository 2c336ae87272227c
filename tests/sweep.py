"""Sweep: candidate default settings over seeds, for time to solve and for staying solved.

Run it on one core, one training at a time:

    taskset -c 1 python tests/sweep.py --settings defaults before double --seeds 0 1 2 5

For each setting and seed it runs `dqn_cartpole.py train --quiet --seed SEED --no-early-stop FLAGS`
in a temporary folder, through a small driver (this file, called with --drive) whose RunLog ends
the run `--stay` env steps after the first passed check, or at `--give-up` env steps without one.
Up to the check, such a run is the early-stop run step for step, so one run gives both measures
of tests/benchmark.py's section 4: S, the env step of the passed check, and the share of greedy
evaluations >= 475 at env steps in (S, S + stay]. It prints a line per finished seed, then a table
per setting and a frontier table of all of them. Not a test: pytest does not collect it.

Every setting in SETTINGS is the defaults of commit bb9b2db (BEFORE: plain DQN, 4 gradient steps
every 8 env steps, after the check learning rate 1e-4 and tau 0.002) plus its own flags, as it was
measured when the present defaults were chosen; "defaults" is the script's defaults as they are now
(d16x8-mid), and NAME=FLAGS measures FLAGS on top of them. The whole frontier, all settings on seeds
0-9, takes about 2 hours on one core. Issue 37's new ingredients (n-step returns, LayerNorm, a dueling
head, a memory that keeps its falls) were measured at commit d83cfb4, where their flags exist:
`git checkout d83cfb4 -- dqn_cartpole.py`, then NAME=FLAGS with the flags tests/README.md gives.
"""

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from statistics import median

from benchmark import RUN, SOLVED, dqn, evaluations, read_log, staying_solved  # the same measures

THRESHOLD = 475  # CartPole-v1's reward threshold

# name -> extra `train` flags on top of BEFORE: the settings measured when today's defaults were chosen
# (tests/README.md has their figures). NAME=FLAGS on the command line measures FLAGS on today's defaults.
# D16: Double DQN, 8 gradient steps per call every 16 env steps (the default's ratio in half the calls);
# S500: Double DQN learning from 500 transitions on.
D16 = ["--double-dqn", "--train-every", "16", "--steps-per-execution", "8"]
BEFORE = ["--no-double-dqn", "--train-every", "8", "--steps-per-execution", "4", "--solved-learning-rate", "1e-4",
          "--solved-target-tau", "0.002"]  # fmt: skip
S500 = ["--double-dqn", "--learning-starts", "500"]
SETTINGS = {
    "before": [],
    "slower": ["--solved-learning-rate", "3e-5", "--solved-target-tau", "0.001"],
    "slowest": ["--solved-learning-rate", "1e-5", "--solved-target-tau", "0.0005"],
    "gamma0.98": ["--gamma", "0.98"],
    "double": ["--double-dqn"],
    "double-lr2e-3": ["--double-dqn", "--learning-rate", "2e-3"],
    "double-eps2000": ["--double-dqn", "--epsilon-decay-steps", "2000"],
    "double-epsend0.01": ["--double-dqn", "--epsilon-end", "0.01"],
    "double-starts500": S500,
    "double-starts500-noslow": [*S500, "--solved-learning-rate", "1e-3", "--solved-target-tau", "0.02"],
    "double-starts500-mid": [*S500, "--solved-learning-rate", "3e-4", "--solved-target-tau", "0.005"],
    "double-batch256": ["--double-dqn", "--batch-size", "256"],
    "double-gradient6": ["--double-dqn", "--steps-per-execution", "6"],
    "double-tau0.03": ["--double-dqn", "--target-tau", "0.03"],
    "double-train16x8": D16,
    "double-train16x8-starts500": [*D16, "--learning-starts", "500"],
    "d16x8-slower": [*D16, "--solved-learning-rate", "3e-5", "--solved-target-tau", "0.001"],
    "d16x8-noslow": [*D16, "--solved-learning-rate", "1e-3", "--solved-target-tau", "0.02"],
    "d16x8-mid": [*D16, "--solved-learning-rate", "3e-4", "--solved-target-tau", "0.005"],
    "d16x8-lr2e-4-tau0.005": [*D16, "--solved-learning-rate", "2e-4", "--solved-target-tau", "0.005"],
    "d16x8-lr3e-4-tau0.0075": [*D16, "--solved-learning-rate", "3e-4", "--solved-target-tau", "0.0075"],
    "d16x8-lr3e-4-tau0.01": [*D16, "--solved-learning-rate", "3e-4", "--solved-target-tau", "0.01"],
    "d16x8-lr5e-4-tau0.01": [*D16, "--solved-learning-rate", "5e-4", "--solved-target-tau", "0.01"],
}


def drive(stay: int, train_args: list[str]) -> int:
    """Run `train TRAIN_ARGS` in this process, ending it `stay` env steps after the first passed check."""

    class StayThenStop(dqn.RunLog):
        def evaluate(self, run):
            solved_before = self.standing.solved_at is not None
            super().evaluate(run)
            if not solved_before and self.standing.solved_at is not None:  # this evaluation passed the check
                self.config.total_steps = run.env_steps + stay  # the loop reads run.config, this same object

    dqn.RunLog = StayThenStop  # what train_and_save builds
    return dqn.main(["train", *train_args])


def run_seed(flags: list[str], seed: int, stay: int, give_up: int) -> dict:
    """One seed of one setting: S, the share of later evaluations >= 475, and the seconds it took."""
    with tempfile.TemporaryDirectory() as tmp:
        train_args = ["--quiet", "--seed", str(seed), "--no-early-stop", "--total-steps", str(give_up),
                      "--episodes", "1000000", "--models-dir", "m", "--plots-dir", "p", *flags]  # fmt: skip
        command = [sys.executable, str(Path(__file__).resolve()), "--drive", str(stay), "--", *train_args]
        start = time.perf_counter()
        result = subprocess.run(command, cwd=tmp, capture_output=True, text=True)
        seconds = time.perf_counter() - start
        if result.returncode != 0:
            raise SystemExit(f"training failed: {' '.join(train_args)}\n{result.stderr[-2000:]}")
        rows = read_log(Path(tmp) / "p" / RUN / "training_log.csv")
    match = SOLVED.search(result.stdout)
    if match is None:
        return {"seed": seed, "solved": False, "seconds": seconds}
    step = int(match.group(2))
    later = [value for at, value in evaluations(rows) if step < at <= step + stay]
    share = staying_solved(later, THRESHOLD)[0] if later else 0.0
    return {"seed": seed, "solved": True, "step": step, "share": share, "count": len(later),
            "training": float(match.group(3)), "seconds": seconds}  # fmt: skip


def describe(r: dict) -> str:
    if not r["solved"]:
        return f"seed {r['seed']}: not solved ({r['seconds']:.0f} s)"
    return (f"seed {r['seed']}: S {r['step']:,}, {r['share']:.0%} of {r['count']} later evaluations >= {THRESHOLD} "
            f"({r['training']:.1f} s of training to S, {r['seconds']:.0f} s whole run)")  # fmt: skip


def summary(results: list[dict]) -> dict:
    solved = [r for r in results if r["solved"]]
    shares = [r["share"] if r["solved"] else 0.0 for r in results]  # an unsolved seed never stays solved
    return {
        "median": median(r["step"] for r in solved) if len(solved) == len(results) else None,
        "worst": min(shares),
        "staying": sum(share >= 0.9 for share in shares),
        "solved": len(solved),
        "seconds": median(r["seconds"] for r in results),
    }


def shown(name: str, flags: list[str]) -> str:
    """A setting's flags as the tables show them: its own, on top of BEFORE (SETTINGS) or of today's DEFAULTS."""
    if name == "defaults":
        return "(today's defaults)"
    return " ".join(["BEFORE" if name in SETTINGS else "DEFAULTS", *flags])


def setting_table(name: str, flags: list[str], results: list[dict]) -> str:
    s = summary(results)
    lines = [f"\n### {name}: `{shown(name, flags)}`\n", "| seed | S (env steps) | share >= 475 |",
             "| ---: | ---: | ---: |"]  # fmt: skip
    for r in results:
        cells = f"{r['step']:,} | {r['share']:.0%} of {r['count']}" if r["solved"] else "not solved | 0%"
        lines.append(f"| {r['seed']} | {cells} |")
    median_s = f"{s['median']:,.0f}" if s["median"] is not None else "n/a (not every seed solved)"
    lines.append(f"\nmedian S {median_s}; worst share {s['worst']:.0%}; seeds solved {s['solved']} of {len(results)}")
    return "\n".join(lines)


def frontier_table(all_results: dict[str, tuple[list[str], list[dict]]]) -> str:
    lines = ["\n| setting | flags | seeds | median S | worst share | seeds >= 90% | s per seed (median) |",
             "| --- | --- | --- | ---: | ---: | ---: | ---: |"]  # fmt: skip
    for name, (flags, results) in all_results.items():
        s = summary(results)
        seeds = " ".join(str(r["seed"]) for r in results)
        median_s = f"{s['median']:,.0f}" if s["median"] is not None else f"{s['solved']}/{len(results)} solved"
        lines.append(f"| {name} | `{shown(name, flags)}` | {seeds} | {median_s} | {s['worst']:.0%} | "
                     f"{s['staying']}/{len(results)} | {s['seconds']:.0f} |")  # fmt: skip
    return "\n".join(lines)


def parse_setting(text: str) -> tuple[str, list[str]]:
    """NAME from SETTINGS (on BEFORE), or NAME=FLAGS on today's defaults, e.g. 'lr2e-3=--learning-rate 2e-3'."""
    name, _, flags = text.partition("=")
    if flags:
        return name, flags.split()
    if name == "defaults":
        return name, []
    if name not in SETTINGS:
        raise SystemExit(f"unknown setting {name!r}: defaults, one of {', '.join(SETTINGS)}, or NAME=FLAGS")
    return name, SETTINGS[name]


def main() -> None:
    if sys.argv[1:2] == ["--drive"]:  # the subprocess of run_seed: --drive STAY -- TRAIN_ARGS
        sys.exit(drive(int(sys.argv[2]), sys.argv[4:]))
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--settings", nargs="+", default=["defaults"], metavar="NAME",
                        help=f"defaults, names from SETTINGS ({', '.join(SETTINGS)}) or NAME=FLAGS")  # fmt: skip
    parser.add_argument("--seeds", type=int, nargs="+", default=list(range(10)))
    parser.add_argument("--stay", type=int, default=30_000, help="env steps trained on after the passed check")
    parser.add_argument("--give-up", type=int, default=60_000, help="env steps without a passed check: not solved")
    parser.add_argument("--append", type=Path, metavar="FILE", help="also append every line printed to FILE")
    args = parser.parse_args()

    def say(text: str) -> None:
        print(text, flush=True)
        if args.append:
            with open(args.append, "a") as f:
                f.write(text + "\n")

    all_results = {}
    for name, flags in map(parse_setting, args.settings):
        results = []
        for seed in args.seeds:
            base = BEFORE if name in SETTINGS else []  # NAME=FLAGS: on today's defaults
            results.append(run_seed([*base, *flags], seed, args.stay, args.give_up))
            say(f"- {name}: {describe(results[-1])}")
        all_results[name] = (flags, results)
        say(setting_table(name, flags, results))
    say(frontier_table(all_results))


if __name__ == "__main__":
    main()
