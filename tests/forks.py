"""Forks: staying solved measured on fixed solved networks, so that two post-check settings can be told apart.

Run it on one core, one training at a time:

    taskset -c 1 python tests/forks.py run --name defaults --seeds 0-19 --k 2 --out ~/forks/results.jsonl
    taskset -c 1 python tests/forks.py run --script old.py --name n3-ln --pre n_step=3 layer_norm=True \
        --post today one-step=one_step=1 slower=learning_rate=1e-4,target_tau=0.001 --out ~/forks/results.jsonl
    python tests/forks.py report ~/forks/results.jsonl --baseline defaults/today

For each seed, `run` trains one run of the pre-check setting (the script's Config with --pre's fields) to its
first passed check, by the script's own screen -> check protocol (`judge`, `run_episodes`, `evaluation_envs`,
`eval_seed`: a screen of 10 greedy episodes every 1,000 env steps, a check of 100 at the threshold, 475), and keeps
that solved state in memory: both networks' weights, Adam's variables, the replay memory, the envs, the random
streams and the counters. From it, for each --post setting, K continuations (forks) of --stay env steps: fork 0
goes on with the run's own random streams (with today's post-check rates it is the script's `--no-early-stop` run
step for step), fork k > 0 with the exploration and replay streams reseeded from (seed, k). A post-check setting is
applied at the check, as `RunLog.slow_down` applies today's: learning rate 3e-4 and target tau 0.005, plus what
its fields ask (Post below). A fork's share is the fraction of its screens at env steps in (S, S + stay] that are
>= 475 (a last screen at the end, as a run that ends on its budget has). Every post setting of a seed forks from the
same solved state, so the settings are paired seed by seed and a seed's pre-check run is paid for once.

Only Part 1 of the script (new_run, train, Bookkeeping, Config) and its evaluation functions (judge, Standing,
run_episodes, evaluation_envs, eval_seed) are used, so --script can be an older commit's file (`git show
d83cfb4:dqn_cartpole.py > old.py` has --n-step, --layer-norm, --dueling, --keep-falls as Config fields).

`run` prints a line per seed and the tables at the end, and appends JSON lines to --out: one per seed's check
(with diagnostics of the solved network: the check's margin and worst episode, the mean max Q and the action gap
over the memory's states, ...) and one per fork. `report` re-prints the tables from such files: per row
(SETTING/POST) the median env steps to the check, each seed's mean share over its forks, their mean, the seeds at
90% or more, a two-sided Wilcoxon signed-rank test against --baseline over the seeds both have, and the core-minutes
the row cost (its forks, plus its setting's pre-check runs); and the rank correlation of each diagnostic with the
seeds' shares. Not a test: pytest does not collect it (tests/test_forks.py tests it on tiny budgets).
"""

from __future__ import annotations

import argparse
import ast
import copy
import dataclasses
import importlib.util
import json
import math
import sys
import time
from collections import deque
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
EVAL_EVERY, SCREEN_EPISODES, CHECK_EPISODES = 1000, 10, 100  # the script's defaults (Settings): its protocol
STAY, GIVE_UP = 30_000, 60_000  # env steps trained on after the check; without one by then: not solved


def load_script(path: str | Path, name: str = "forked_script"):
    """The script at `path` as a module (it loads TensorFlow as it is imported)."""
    spec = importlib.util.spec_from_file_location(name, Path(path))
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up while the file defines them
    spec.loader.exec_module(module)
    return module


# ---- Statistics, in numpy: average ranks, Spearman's rank correlation, Wilcoxon's signed-rank test -------------
def average_ranks(values) -> np.ndarray:
    """Ranks 1..n of `values`, ties sharing the mean of their ranks."""
    values = np.round(np.asarray(values, float), 12)  # equal shares computed two ways may differ in the last bit
    ranks = np.empty(len(values))
    ranks[np.argsort(values, kind="stable")] = np.arange(1, len(values) + 1)
    for value in np.unique(values):
        tied = values == value
        ranks[tied] = ranks[tied].mean()
    return ranks


def spearman(x, y) -> float:
    """Spearman's rank correlation (ties averaged); nan where either side is constant."""
    rx, ry = average_ranks(x), average_ranks(y)
    if len(rx) < 2 or rx.std() == 0 or ry.std() == 0:
        return math.nan
    return float(np.corrcoef(rx, ry)[0, 1])


def wilcoxon(x, y, exact_up_to: int = 25) -> dict:
    """Two-sided Wilcoxon signed-rank test of the paired differences x - y, zero differences dropped.

    Exact up to `exact_up_to` nonzero differences: W+ (the sum of the positive differences' ranks) over all 2^n
    sign patterns, counted by dynamic programming over the doubled ranks (tied ranks are halves), so ties are
    exact too. Beyond, the normal approximation with the tie correction (no continuity correction)."""
    d = np.asarray(x, float) - np.asarray(y, float)
    d = d[np.abs(d) > 1e-12]
    n = len(d)
    if n == 0:
        return {"n": 0, "w_plus": 0.0, "w_minus": 0.0, "p": 1.0, "method": "no nonzero difference"}
    ranks = average_ranks(np.abs(d))
    w_plus, w_minus = float(ranks[d > 0].sum()), float(ranks[d < 0].sum())
    if n <= exact_up_to:
        doubled = np.rint(2 * ranks).astype(int)
        counts = np.zeros(doubled.sum() + 1)
        counts[0] = 1.0
        for r in doubled:  # each rank either joins W+ or not
            counts[r:] = counts[r:] + counts[: len(counts) - r].copy()
        probs, w = counts / 2.0**n, int(round(2 * w_plus))
        p = 2 * min(probs[: w + 1].sum(), probs[w:].sum())
        return {"n": n, "w_plus": w_plus, "w_minus": w_minus, "p": min(1.0, float(p)), "method": "exact"}
    _, tie_sizes = np.unique(np.round(np.abs(d), 12), return_counts=True)
    variance = n * (n + 1) * (2 * n + 1) / 24 - float((tie_sizes**3 - tie_sizes).sum()) / 48
    z = (w_plus - n * (n + 1) / 4) / math.sqrt(variance)
    return {"n": n, "w_plus": w_plus, "w_minus": w_minus, "p": math.erfc(abs(z) / math.sqrt(2)), "method": "normal"}


# ---- The post-check settings -------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Post:
    """What changes at the passed check. The defaults are today's (RunLog.slow_down's) and nothing else."""

    learning_rate: float = 3e-4  # Adam's learning rate from the check on
    target_tau: float = 0.005  # Polyak step from the check on (ignored with hard_every)
    one_step: bool = False  # store 1-step transitions from the check on (an --n-step memory's older ones age out)
    hard_every: int = 0  # > 0: no Polyak averaging, a hard copy into the target network every this many updates
    train_every: int = 0  # > 0: env steps between two compiled calls from the check on
    steps_per_execution: int = 0  # > 0: gradient steps per call from the check on
    memory_size: int = 0  # > 0: the memory's capacity from the check on (it keeps what it holds)
    amsgrad: bool = False  # Adam with AMSGrad from the check on (its moments carried over)


def parse_post(text: str) -> tuple[str, Post]:
    """NAME or NAME=FIELD=VALUE,FIELD=VALUE: e.g. 'slower=learning_rate=1e-4,target_tau=0.001'."""
    name, _, spec = text.partition("=")
    fields = {f.name: f for f in dataclasses.fields(Post)}
    values = {}
    for item in filter(None, spec.split(",")):
        key, _, value = item.partition("=")
        if key not in fields:
            raise SystemExit(f"unknown post-check field {key!r}: one of {', '.join(fields)}")
        values[key] = bool(int(value)) if fields[key].type == "bool" else type(getattr(Post(), key))(float(value))
    return name, Post(**values)


def parse_pre(items: list[str], config_class) -> dict:
    """FIELD=VALUE Config fields of the pre-check setting (a Python literal, else a string)."""
    names, values = {f.name for f in dataclasses.fields(config_class)}, {}
    for item in items:
        key, _, value = item.partition("=")
        if key not in names:
            raise SystemExit(f"the script's Config has no field {key!r}")
        try:
            values[key] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            values[key] = value
    return values


def parse_seeds(items: list[str]) -> list[int]:
    """0-19 or 0 1 2 or both."""
    seeds = []
    for item in items:
        low, _, high = item.partition("-")
        seeds += list(range(int(low), int(high or low) + 1))
    return seeds


# ---- A run to its check, its solved state, and forks from it -----------------------------------------------------
class Screens:
    """Bookkeeping for the script's train(): its screen -> check protocol before the check, screens after it."""

    def __init__(self, dqn, seed: int, env_id: str, threshold: float | None = None):
        self.dqn, self.seed = dqn, seed
        self.base = dqn.Bookkeeping()
        self.threshold = threshold or dqn.gym.spec(env_id).reward_threshold  # 475 for CartPole-v1
        self.screen_envs = dqn.evaluation_envs(env_id, SCREEN_EPISODES)
        self.check_envs = dqn.evaluation_envs(env_id, CHECK_EPISODES)
        self.standing, self.next_eval, self.last_eval = dqn.Standing(), EVAL_EVERY, None
        self.solved, self.screens, self.check_returns, self.stop = False, [], None, False

    def episodes_finished(self, run, returns, lengths, epsilon) -> None:
        self.base.episodes_finished(run, returns, lengths, epsilon)
        if run.env_steps >= self.next_eval:  # the script's cadence: the first episode end past each 1,000
            self.next_eval = (run.env_steps // EVAL_EVERY + 1) * EVAL_EVERY
            self.evaluate(run)

    def greedy(self, run, envs, use: str) -> list[float]:
        return self.dqn.run_episodes(run.agent.greedy_actions, envs, self.dqn.eval_seed(run.config.seed, use))

    def evaluate(self, run) -> None:
        screen, self.last_eval = float(np.mean(self.greedy(run, self.screen_envs, "screen"))), run.env_steps
        self.screens.append((run.env_steps, screen))
        if self.solved:  # after the check: screens only (its later checks choose best.keras, not the training)
            return
        args = (self.threshold, run.env_steps, run.episodes, True)
        verdict = self.dqn.judge(self.standing, screen, None, *args)
        if verdict.check:
            self.check_returns = self.greedy(run, self.check_envs, "check")
            verdict = self.dqn.judge(self.standing, screen, float(np.mean(self.check_returns)), *args)
        self.standing = verdict.standing
        if verdict.solved:
            self.solved = self.stop = True  # train() returns after this env step: the solved state

    def finish(self, run) -> None:
        if self.last_eval != run.env_steps:  # as the script's RunLog.finish: a run ends with a screen
            self.evaluate(run)


def take_snapshot(run, screens: Screens) -> dict:
    """Everything the next env step depends on, copied."""
    agent = run.agent
    return {
        "weights": agent.q_network.get_weights(),
        "target": agent.target_network.get_weights(),
        "optimizer": [v.numpy() for v in agent.optimizer.variables],
        "tau": float(agent.tau.numpy()),
        "memory": copy.deepcopy(run.memory),
        "envs": copy.deepcopy(run.envs),
        "rng": copy.deepcopy(run.rng),
        "run": {
            f: copy.deepcopy(getattr(run, f)) for f in ("config", "states", "env_steps", "episodes", "loss", "mean_q")
        },
        "next_eval": screens.next_eval,
    }


def restore(run, snapshot: dict, agent_parts: dict) -> None:
    """Put `run` back into the snapshot's state (also undoing what a Post changed)."""
    agent = run.agent
    agent.optimizer, agent._learn = agent_parts["optimizer"], agent_parts["learn"]
    agent.__dict__.pop("learn", None)  # a hard_every wrapper
    agent.q_network.set_weights(snapshot["weights"])
    agent.target_network.set_weights(snapshot["target"])
    for variable, value in zip(agent.optimizer.variables, snapshot["optimizer"]):
        variable.assign(value)
    agent.tau.assign(snapshot["tau"])
    run.memory, run.envs, run.rng = (copy.deepcopy(snapshot[k]) for k in ("memory", "envs", "rng"))
    for field, value in snapshot["run"].items():
        setattr(run, field, copy.deepcopy(value))


def apply_post(dqn, run, post: Post) -> None:
    """The post-check setting, at the check: today's rates changed as `post` says, and its mechanisms."""
    agent, config = run.agent, run.config
    if post.amsgrad:  # a new Adam with AMSGrad, its moments (and max of the second) carried over; recompiled
        old = agent.optimizer
        agent.optimizer = dqn.keras.optimizers.Adam(
            post.learning_rate, amsgrad=True, global_clipnorm=old.global_clipnorm
        )
        agent.optimizer.build(agent.q_network.trainable_variables)
        agent.optimizer.iterations.assign(old.iterations)
        for new, was in zip(agent.optimizer._momentums + agent.optimizer._velocities, old._momentums + old._velocities):
            new.assign(was)
        for hat, velocity in zip(agent.optimizer._velocity_hats, old._velocities):
            hat.assign(velocity)
        agent._learn = dqn.compiled(agent._gradient_steps)
    agent.optimizer.learning_rate.assign(post.learning_rate)
    agent.tau.assign(0.0 if post.hard_every else post.target_tau)
    if post.hard_every:
        learn, done = agent.learn, [0]

        def learn_then_copy(stacked):
            result = learn(stacked)
            done[0] += len(stacked.rewards)
            if done[0] >= post.hard_every:
                done[0] -= post.hard_every
                agent.target_network.set_weights(agent.q_network.get_weights())
            return result

        agent.learn = learn_then_copy
    config.train_every = post.train_every or config.train_every
    config.steps_per_execution = post.steps_per_execution or config.steps_per_execution
    if post.memory_size:
        run.memory.transitions = deque(run.memory.transitions, maxlen=post.memory_size)
    if post.one_step:
        if not hasattr(run.memory, "windows"):
            raise SystemExit("one_step needs a script whose memory has n-step windows (d83cfb4's)")
        run.memory.n_step = 1
        for window in run.memory.windows:  # each env's last n-1 steps, not yet stored: dropped (at most 16)
            window.clear()


def diagnostics(run, screens: Screens) -> dict:
    """Cheap measures of the solved network at its check, for what tells a brittle one from a robust one."""
    states = np.array([t.state for t in run.memory.transitions], np.float32)
    q = np.asarray(run.agent.q_network(states))
    top2 = np.sort(q, axis=1)[:, -2:]
    gap = top2[:, 1] - top2[:, 0]
    check = np.asarray(screens.check_returns)
    return {
        "check_margin": float(check.mean() - screens.threshold),
        "check_worst": float(check.min()),
        "check_below": int((check < screens.threshold).sum()),
        "screen": screens.screens[-1][1],
        "mean_max_q": float(q.max(axis=1).mean()),
        "mean_gap": float(gap.mean()),
        "median_gap": float(np.median(gap)),
        "gap_below_0.1": float((gap < 0.1).mean()),
        "falls_share": float(np.mean([t.terminated for t in run.memory.transitions])),
        "td_loss": float(run.loss),
        "episodes": int(run.episodes),
    }


def fork_seed(k: int, seed: int) -> tuple[np.random.Generator, np.random.Generator]:
    exploration, replay = np.random.SeedSequence([seed, k, 45]).spawn(2)
    return np.random.default_rng(exploration), np.random.default_rng(replay)


def run_seed(
    dqn, pre, posts: dict[str, Post], seed: int, k_forks: int, stay=STAY, give_up=GIVE_UP, say=print, threshold=None
):
    """One seed: its run to the check, then k_forks forks per post setting. Returns (check record, fork records).

    `threshold` (the env's, 475, unless given) is for tests on tiny budgets."""
    start = time.perf_counter()
    config = dqn.Config(**{**pre, "seed": seed, "total_steps": give_up, "episodes": 10**9})
    run = dqn.new_run(config)
    screens = Screens(dqn, seed, config.env_id, threshold)
    dqn.train(run, screens)
    check = {"seed": seed, "solved": screens.solved, "step": run.env_steps if screens.solved else None}
    check["seconds"] = time.perf_counter() - start
    forks = []
    if not screens.solved:
        say(f"seed {seed}: no passed check in {give_up:,} env steps ({check['seconds']:.0f} s)")
        return check, forks
    check["diagnostics"] = diagnostics(run, screens)
    snapshot, parts = take_snapshot(run, screens), {"optimizer": run.agent.optimizer, "learn": run.agent._learn}
    for name, post in posts.items():
        for k in range(k_forks):
            begin = time.perf_counter()
            restore(run, snapshot, parts)
            if k:
                run.rng, run.memory.rng = fork_seed(k, seed)
            apply_post(dqn, run, post)
            screens.screens, screens.next_eval, screens.stop = [], snapshot["next_eval"], False
            run.config.total_steps = check["step"] + stay
            dqn.train(run, screens)
            screens.finish(run)
            later = [value for at, value in screens.screens if check["step"] < at <= check["step"] + stay]
            share = float(np.mean([value >= screens.threshold for value in later]))
            forks.append({"seed": seed, "post_name": name, "post": dataclasses.asdict(post), "k": k,
                          "check_step": check["step"], "screens": later, "share": share,
                          "seconds": time.perf_counter() - begin})  # fmt: skip
    shares = "; ".join(
        f"{name} " + " ".join(f"{f['share']:.0%}" for f in forks if f["post_name"] == name) for name in posts
    )
    total = time.perf_counter() - start
    say(f"seed {seed}: check at {check['step']:,} env steps ({check['seconds']:.0f} s); {shares} ({total:.0f} s)")
    return check, forks


# ---- Tables ------------------------------------------------------------------------------------------------------
def read_records(paths: list[Path]) -> list[dict]:
    return [json.loads(line) for path in paths for line in open(path) if line.strip()]


def rows_of(records: list[dict]) -> dict[str, dict]:
    """SETTING/POST -> its checks (by seed), its forks' shares (by seed) and its cost in seconds (later records win)."""
    checks = {}
    for r in records:
        if r["type"] == "check":
            checks.setdefault(r["setting"], {})[r["seed"]] = r
    rows = {}
    for r in records:
        if r["type"] == "fork":
            row = rows.setdefault(f"{r['setting']}/{r['post_name']}", {"setting": r["setting"], "forks": {}})
            row["forks"].setdefault(r["seed"], {})[r["k"]] = r
    for row in rows.values():  # an unsolved seed forks nothing and never stays solved: share 0
        row["checks"] = checks[row["setting"]]
        row["shares"] = {
            seed: float(np.mean([f["share"] for f in row["forks"][seed].values()])) if c["solved"] else 0.0
            for seed, c in sorted(row["checks"].items())
            if not c["solved"] or seed in row["forks"]
        }
        row["k"] = max(len(f) for f in row["forks"].values())
        fork_seconds = sum(f["seconds"] for forks in row["forks"].values() for f in forks.values())
        row["seconds"] = fork_seconds + sum(row["checks"][seed]["seconds"] for seed in row["shares"])
    return rows


def summary(row: dict, baseline: dict | None) -> dict:
    seeds, checks = list(row["shares"]), row["checks"]
    steps = [checks[s]["step"] for s in seeds if checks[s]["solved"]]
    shares = np.array([row["shares"][s] for s in seeds])
    out = {
        "seeds": seeds,
        "solved": len(steps),
        "median_steps": float(np.median(steps)) if steps else math.nan,
        "mean_share": float(shares.mean()),
        "at_90": int((shares >= 0.9 - 1e-9).sum()),
        "core_minutes": row["seconds"] / 60,
        "test": None,
    }
    if baseline is not None and baseline is not row:
        common = [s for s in seeds if s in baseline["shares"]]
        test = wilcoxon([row["shares"][s] for s in common], [baseline["shares"][s] for s in common])
        out["test"] = {**test, "seeds": len(common)}
    return out


def seeds_text(seeds: list[int]) -> str:
    return f"{seeds[0]}-{seeds[-1]}" if seeds == list(range(seeds[0], seeds[-1] + 1)) else " ".join(map(str, seeds))


def rule3(s: dict, base: dict | None, seeds: int = 20) -> str:
    """Issue 45's rule: median <= 8,000, share at most 3 points below the defaults', p >= 0.05, every seed solved."""
    if base is None or s["test"] is None:
        return "(baseline)"
    fails = []
    fails += [f"median {s['median_steps']:,.0f} > 8,000"] if not s["median_steps"] <= 8000 else []
    fails += ["share > 3 points below"] if s["mean_share"] < base["mean_share"] - 0.03 else []
    fails += [f"p {s['test']['p']:.3f} < 0.05"] if s["test"]["p"] < 0.05 else []
    fails += [f"{s['solved']}/{len(s['seeds'])} solved"] if s["solved"] < len(s["seeds"]) else []
    fails += [f"only {len(s['seeds'])} seeds"] if len(s["seeds"]) < seeds else []
    return "passes" if not fails else "fails: " + ", ".join(fails)


def tables(records: list[dict], baseline_name: str | None) -> str:
    rows = rows_of(records)
    baseline = rows.get(baseline_name)
    base = summary(baseline, None) if baseline else None
    lines = ["| row | seeds | K | median env steps to the check | mean share | seeds >= 90% | p vs baseline (n) "
             "| core-min | rule 3 |", "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | --- |"]  # fmt: skip
    for name, row in rows.items():
        s = summary(row, baseline)
        p = f"{s['test']['p']:.3f} ({s['test']['n']})" if s["test"] else "-"
        median = f"{s['median_steps']:,.0f}" + ("" if s["solved"] == len(s["seeds"]) else f" ({s['solved']} solved)")
        at_90, minutes = f"{s['at_90']}/{len(s['seeds'])}", f"{s['core_minutes']:.1f}"
        lines.append(f"| {name} | {seeds_text(s['seeds'])} | {row['k']} | {median} | {s['mean_share']:.1%} | "
                     f"{at_90} | {p} | {minutes} | {rule3(s, base)} |")  # fmt: skip
    for name, row in rows.items():
        lines += ["", f"{name}: per seed (env steps to the check; each fork's share; their mean)", ""]
        for seed, share in row["shares"].items():
            c = row["checks"][seed]
            if not c["solved"]:
                lines.append(f"- seed {seed}: not solved")
                continue
            forks = " ".join(f"{row['forks'][seed][k]['share']:.0%}" for k in sorted(row["forks"][seed]))
            lines.append(f"- seed {seed}: {c['step']:,}; {forks}; {share:.0%}")
        spread = [np.ptp([f["share"] for f in fs.values()]) for fs in row["forks"].values() if len(fs) > 1]
        if spread:  # how much a seed's fate is set at its check: its forks' range against the seeds' spread
            means = list(row["shares"].values())
            lines.append(f"\nrange of a seed's fork shares: mean {np.mean(spread):.1%}; SD of the seeds' means: "
                         f"{np.std(means, ddof=1):.1%}")  # fmt: skip
    lines += ["", "rank correlation (Spearman) of each diagnostic at the check with the seed's mean share:", ""]
    names = sorted({k for r in records if r["type"] == "check" and r["solved"] for k in r["diagnostics"]})
    lines.append("| row | " + " | ".join(names) + " |")
    lines.append("| --- |" + " ---: |" * len(names))
    for name, row in rows.items():
        solved = [s for s in row["shares"] if row["checks"][s]["solved"]]
        shares = [row["shares"][s] for s in solved]
        cells = [spearman([row["checks"][s]["diagnostics"][d] for s in solved], shares) for d in names]
        lines.append(f"| {name} | " + " | ".join(f"{c:+.2f}" for c in cells) + " |")
    return "\n".join(lines)


# ---- The command line --------------------------------------------------------------------------------------------
def run_command(args) -> None:
    dqn = load_script(args.script)
    pre = parse_pre(args.pre, dqn.Config)
    posts = dict(map(parse_post, args.post))
    out = args.out.expanduser()
    out.parent.mkdir(parents=True, exist_ok=True)
    common = {"setting": args.name, "script": str(args.script), "pre": pre}
    for seed in parse_seeds(args.seeds):
        check, forks = run_seed(dqn, pre, posts, seed, args.k, args.stay, args.give_up)
        with open(out, "a") as f:
            f.write(json.dumps({"type": "check", **common, **check}) + "\n")
            for fork in forks:
                f.write(json.dumps({"type": "fork", **common, **fork}) + "\n")
        sys.stdout.flush()
    shown = {args.name, args.baseline.split("/")[0]}
    records = [r for r in read_records([out]) if r["setting"] in shown]
    print(tables(records, args.baseline))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    run = commands.add_parser("run", help="measure a pre-check setting and its post-check settings")
    run.add_argument("--script", type=Path, default=ROOT / "dqn_cartpole.py", help="the script to measure")
    run.add_argument("--name", default="defaults", help="the pre-check setting's name")
    run.add_argument("--pre", nargs="*", default=[], metavar="FIELD=VALUE", help="Config fields, e.g. n_step=3")
    run.add_argument("--post", nargs="+", default=["today"], metavar="NAME[=FIELD=VALUE,...]", help="see Post")
    run.add_argument("--seeds", nargs="+", default=["0-19"])
    run.add_argument("--k", type=int, default=2, help="forks per seed and post setting")
    run.add_argument("--stay", type=int, default=STAY)
    run.add_argument("--give-up", type=int, default=GIVE_UP)
    run.add_argument("--out", type=Path, required=True, help="JSON lines appended here")
    run.add_argument("--baseline", default="defaults/today", help="the row the p-values are against")
    report = commands.add_parser("report", help="the tables again, from JSON lines")
    report.add_argument("files", type=Path, nargs="+")
    report.add_argument("--baseline", default="defaults/today")
    args = parser.parse_args(argv)
    if args.command == "run":
        run_command(args)
    else:
        print(tables(read_records(args.files), args.baseline))


if __name__ == "__main__":
    main()
