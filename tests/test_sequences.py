"""Command sequences as a user types them (issue 38, item 4): a Hypothesis state machine whose every rule is one real
`python dqn_cartpole.py ...` command (or a user's cp, mv, rm, truncation) in a folder of its own, checked after each
step against a model of which runs exist, where they are and which of their files were damaged.

    DQN_SEQUENCE_STEPS=40 DQN_SEQUENCE_EXAMPLES=8 taskset -c 1 python -m pytest -q tests/test_sequences.py

DQN_SEQUENCE_STEPS (steps per sequence, the first command included) and DQN_SEQUENCE_EXAMPLES (sequences) set the
length; the defaults keep this file to about three minutes. DQN_SEQUENCE_SEED=N draws other sequences than the
fixed ones, DQN_SEQUENCE_LOG=FILE appends one JSON line per step, DQN_SEQUENCE_KEEP=1 keeps a failing sequence's
folder, DQN_SEQUENCE_SHRINK=1 lets Hypothesis shrink a failure (each try reruns its commands: slow)."""

import csv
import dataclasses
import hashlib
import itertools
import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from conftest import SCRIPT, TINY, hashes, headless_env
from hypothesis import HealthCheck, Phase, settings
from hypothesis import seed as hypothesis_seed
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, precondition, rule
from PIL import Image

import dqn_cartpole as dqn

STEPS = int(os.environ.get("DQN_SEQUENCE_STEPS", "8"))
EXAMPLES = int(os.environ.get("DQN_SEQUENCE_EXAMPLES", "3"))
SEED = os.environ.get("DQN_SEQUENCE_SEED")
LOG = os.environ.get("DQN_SEQUENCE_LOG")
KEEP = os.environ.get("DQN_SEQUENCE_KEEP") == "1"
SHRINK = os.environ.get("DQN_SEQUENCE_SHRINK") == "1"

TIMEOUT = 240  # seconds, for any one command
EXIT_CODES = {0, 1, 2, 129, 130, 143}  # done, a save failed, bad input, stopped by SIGHUP, SIGINT, SIGTERM
SIGNALS = [signal.SIGINT, signal.SIGTERM, signal.SIGHUP]
NEW = [*TINY, "--no-early-stop", "--confirm-episodes", "5"]  # a tiny run that never stops early: resumable
LONG = [*NEW, "--total-steps", "4000", "--checkpoint-every", "5"]  # one to interrupt
MORE = 800  # the env steps each resume trains on past its checkpoint
PLAY = ["--episodes", "1", "--max-steps", "60"]
ORDER = itertools.count(1)  # sequences, across the whole session (for the log)


@dataclasses.dataclass
class Run:
    """A run's models folder as the machine believes it is: where its folders are now, whether it is at home there (its
    run.json names it), the checkpoint its run.json names as the latest, and the files the machine damaged."""

    label: str  # its name, or copyK for a copy
    models: Path  # relative to the machine's folder
    plots: Path | None  # its plots folder, where it has one (not a copy's)
    home: bool
    latest: str | None = None
    damaged: dict = dataclasses.field(default_factory=dict)  # file name -> its SHA-256 once damaged (None: deleted)
    away_from: tuple | None = None  # a moved run: the (models, plots) it was moved from

    def __repr__(self):
        return f"{self.label}@{self.models}"


@dataclasses.dataclass
class Done:
    argv: list
    rc: int
    out: list
    err: list
    stderr: str
    seconds: float


def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def csv_rows(path: Path) -> list[dict] | None:
    if not path.is_file():
        return None
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def as_csv(rows: list[dict]) -> list[dict]:
    """A state's log rows as the CSV holds them: every value a string."""
    return [{k: "" if v is None else str(v) for k, v in row.items()} for row in rows]


def without_wall(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in row.items() if k != "wall_seconds"} for row in rows]


def terminal_signals():
    """In the command, before it runs: SIGINT, SIGTERM and SIGHUP as a terminal leaves them. Started in the
    background (`&`) or under nohup, this process ignores some, and its commands would inherit that."""
    for s in SIGNALS:
        signal.signal(s, signal.SIG_DFL)


def state_name(checkpoint: str) -> str:
    return checkpoint.removesuffix(".keras") + ".state.npz"


def within(path: Path, roots) -> bool:
    return any(path == root or root in path.parents for root in roots)


class CommandSequences(RuleBasedStateMachine):
    def __init__(self):
        super().__init__()
        self.dir = Path(tempfile.mkdtemp(prefix="dqn-sequence-")).resolve()
        (self.dir / "gifs").mkdir()
        (self.dir / "gifs" / "notes.txt").write_text("not a GIF\n")  # a file --gif must refuse to replace
        self.runs: list[Run] = []
        self.gifs: list[Path] = []
        self.names = itertools.count(1)
        self.sequence, self.step, self.passed = next(ORDER), 0, True
        self.say(kind="sequence", folder=str(self.dir))

    # ---- Running commands, and what every command must do ------------------------------------------------------
    def say(self, **fields):
        fields = {"sequence": self.sequence, "step": self.step, **fields}
        line = json.dumps(fields, ensure_ascii=False)
        print(line)
        if LOG:
            with open(LOG, "a") as f:
                f.write(line + "\n")

    def begin(self, rule_name: str, **fields):
        self.step += 1
        self.passed = False  # until the step's checks pass
        self.say(kind="step", rule=rule_name, **{k: str(v) for k, v in fields.items()})

    def end(self):
        self.passed = True

    def start(self, argv: list[str]) -> tuple[subprocess.Popen, float]:
        self.say(kind="command", command=shlex.join(["python", "dqn_cartpole.py", *argv]))
        process = subprocess.Popen(
            [sys.executable, str(SCRIPT), *argv],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=self.dir,
            env=headless_env(),
            preexec_fn=terminal_signals,
        )
        return process, time.monotonic()

    def collect(self, process: subprocess.Popen, argv: list[str], started: float) -> Done:
        try:
            stdout, stderr = process.communicate(timeout=max(1.0, TIMEOUT - (time.monotonic() - started)))
        except subprocess.TimeoutExpired:
            process.kill()
            stdout, stderr = process.communicate()
            raise AssertionError(f"{shlex.join(argv)} ran past {TIMEOUT} s; stdout {stdout[-800:]!r}") from None
        done = Done(
            argv,
            process.returncode,
            stdout.strip().splitlines(),
            stderr.strip().splitlines(),
            stderr,
            time.monotonic() - started,
        )
        self.say(
            kind="result",
            command=shlex.join(argv),
            rc=done.rc,
            seconds=round(done.seconds, 1),
            stdout=done.out[:2] + ["..."] * (len(done.out) > 4) + done.out[-2:] * (len(done.out) > 2),
            stderr=stderr[-1500:],
        )
        return done

    def command(self, argv: list[str]) -> Done:
        process, started = self.start(argv)
        return self.collect(process, argv, started)

    def ended(self, done: Done, expected: set[int]):
        """The exit code the rule expects (one of the script's), and never a traceback."""
        assert done.rc in EXIT_CODES, (done.rc, done.argv, done.stderr[-3000:])
        assert done.rc in expected, f"exit {done.rc}, expected {sorted(expected)}: {done.argv}\n{done.stderr[-3000:]}"
        assert "Traceback" not in done.stderr, done.stderr[-3000:]
        if done.rc == 2:
            assert len(done.err) == 1 and done.err[0].startswith("error: "), done.err

    def snapshot(self) -> dict:
        return hashes(self.dir)

    def changed(self, before: dict, after: dict) -> set[Path]:
        return {p for p in before.keys() | after.keys() if before.get(p, 0) != after.get(p, 0)}

    def only_changed(self, before: dict, after: dict, roots, done: Done | list):
        """Nothing changed or appeared but under `roots` (and the models and plots roots, where they are new)."""
        new_roots = [self.dir / r for r in ("models", "plots") if self.dir / r not in before]
        roots = [self.dir / r for r in roots] + new_roots
        stray = sorted(str(p.relative_to(self.dir)) for p in self.changed(before, after) if not within(p, roots))
        argv = done.argv if isinstance(done, Done) else [d.argv for d in done]
        assert not stray, f"{argv} changed files it had no business with: {stray}"

    def kept_its_checkpoints(self, before: dict, after: dict, run: Run):
        """Within a run's own folder: no file vanished, and no checkpoint was written over (names are never reused)."""
        folder = self.dir / run.models
        for path, digest in before.items():
            if path.parent == folder and path.name != "run.json" and not path.name.startswith("best."):
                assert after.get(path, 0) == digest, f"{path.relative_to(self.dir)} was rewritten or removed"
        for root in (run.models, run.plots):
            for path in before:
                if root is not None and within(path, [self.dir / root]):
                    assert path in after, f"{path.relative_to(self.dir)} vanished"

    def whole(self, models: Path, plots: Path, load=True) -> dict:
        """A run's files, whole and consistent: run.json names the folders and a latest checkpoint that loads, the
        CSV is the log saved in that checkpoint, the plot exists, no temporary file is left. Its latest's record."""
        m, p = self.dir / models, self.dir / plots
        info = dqn.read_run_file(m)
        assert info.get("folder") == str(m) and info.get("plots") == str(p), (models, info)
        assert info.get("latest"), (models, info)
        latest = m / info["latest"]
        record = dqn.read_state(latest)[1]
        if load:
            dqn.load_q_network(latest)
        rows = csv_rows(p / "training_log.csv")
        assert rows == as_csv(record["log"]["rows"]), f"{plots}'s CSV is not {latest.name}'s log"
        assert (p / "rewards.png").is_file() and (p / dqn.OWNER).read_text() == str(m)
        files = [f.name for f in (*m.iterdir(), *p.iterdir())]
        left = [name for name in files if name.startswith(".") and name not in (".lock", dqn.OWNER)]
        assert not left, f"temporary files left in {models} or {plots}: {left}"
        return record

    # ---- The model ---------------------------------------------------------------------------------------------
    def homes(self) -> list[Run]:
        return [r for r in self.runs if r.home]

    def pristine(self) -> list[Run]:
        """Runs at home whose run.json, latest checkpoint and CSV the machine left alone: they must resume in place."""
        return [
            r
            for r in self.homes()
            if not {"run.json", r.latest, state_name(r.latest), "training_log.csv", dqn.OWNER} & r.damaged.keys()
        ]

    def away(self) -> list[Run]:
        return [r for r in self.runs if not r.home]

    def next_name(self, prefix: str) -> str:
        """PREFIX_N, N one more than any number taken in either root."""
        pattern = re.compile(re.escape(prefix) + r"_(\d+)")
        taken = [
            int(m[1])
            for root in ("models", "plots")
            if (self.dir / root).is_dir()
            for p in (self.dir / root).iterdir()
            if (m := pattern.fullmatch(p.name))
        ]
        return f"{prefix}_{max(taken, default=0) + 1}"

    def add_run(self, name: str) -> Run:
        run = Run(name, Path("models") / name, Path("plots") / name, True)
        run.latest = dqn.read_run_file(self.dir / run.models)["latest"]
        self.runs.append(run)
        return run

    def refresh(self, run: Run):
        """After a command that went on in `run`: its latest, and the damage it wrote over."""
        info = dqn.read_run_file(self.dir / run.models)
        run.latest = info.get("latest", run.latest)
        for name, digest in list(run.damaged.items()):
            folder = run.plots if name in ("training_log.csv", dqn.OWNER) else run.models
            path = self.dir / folder / name
            if path.is_file() and sha(path) != digest:  # written anew, whole (whole() checked what it must)
                del run.damaged[name]

    def outcomes(self, run: Run, checkpoint: str, by_folder: bool) -> set[str]:
        """How a resume of `checkpoint` of `run` may end: in place, as a new run, or refused (exit 2). Only the
        damaged files make it loose: then working or being refused in one line are both fine."""
        if "run.json" in run.damaged:
            return {"refused"} | ({"new run"} if not by_folder else set())
        base = "in place" if run.home and checkpoint == run.latest and dqn.OWNER not in run.damaged else "new run"
        return {base, "refused"} if {checkpoint, state_name(checkpoint)} & run.damaged.keys() else {base}

    def budget(self, checkpoint: Path) -> int:
        try:
            return dqn.read_state(self.dir / checkpoint)[1]["env_steps"] + MORE
        except ValueError:  # damaged: the command must refuse it before it trains
            return 1600

    def checkpoint_rows(self, checkpoint: Path) -> list[dict] | None:
        try:
            return as_csv(dqn.read_state(self.dir / checkpoint)[1]["log"]["rows"])
        except ValueError:
            return None

    # ---- What a resume must have done --------------------------------------------------------------------------
    def how_it_went(self, done: Done) -> str:
        if done.rc == 2:
            return "refused"
        if done.rc in (0, 129, 130, 143) and done.out and done.out[0].startswith("resuming "):
            return "in place"
        if done.rc in (0, 129, 130, 143) and done.out and done.out[0].startswith("note: "):
            return "new run"
        raise AssertionError(f"{done.argv}: exit {done.rc}, stdout {done.out}, stderr {done.stderr[-2000:]}")

    def went_on_in_place(self, run: Run, checkpoint: str, done: Done, before_csv, saved_rows, budget: int) -> dict:
        assert done.out[0] == f"resuming {run.models.name} at {checkpoint}", done.out
        record = self.whole(run.models, run.plots)
        rows = without_wall(csv_rows(self.dir / run.plots / "training_log.csv"))
        if before_csv is not None:  # the CSV it had: its rows go on, a prefix of the new
            assert rows[: len(before_csv)] == without_wall(before_csv), f"{run}: the CSV did not go on from its rows"
        if saved_rows is not None:
            assert rows[: len(saved_rows)] == without_wall(saved_rows), f"{run}: the CSV is not {checkpoint}'s, on"
        if done.rc == 0:
            assert record["env_steps"] == budget and done.out[-2].startswith(f"done: {run.models.name}, "), done.out
        self.refresh(run)
        return record

    def made_a_new_run(self, done: Done, saved_rows, expected: str | None) -> Run:
        found = re.search(r", so this resume is a new run, (\S+) \(", done.out[0])
        assert found, done.out[0]
        folder = Path(found[1])
        assert folder.parent == Path("models"), done.out[0]  # beside the runs of this folder
        if expected is not None:
            assert folder.name == expected, (done.out[0], expected)
        self.whole(folder, Path("plots") / folder.name)
        rows = without_wall(csv_rows(self.dir / "plots" / folder.name / "training_log.csv"))
        if saved_rows is not None:  # it starts with the CSV as it was at that checkpoint
            assert rows[: len(saved_rows)] == without_wall(saved_rows), f"{folder}: not the checkpoint's CSV, on"
        return self.add_run(folder.name)

    def resume(self, run: Run, target: Path, checkpoint: str, by_folder: bool, extra=()):
        """`train --resume TARGET`, checked as the model says it must go."""
        allowed = self.outcomes(run, checkpoint, by_folder)
        budget = self.budget(run.models / checkpoint)
        saved = self.checkpoint_rows(run.models / checkpoint)
        before_csv = csv_rows(self.dir / run.plots / "training_log.csv") if run.plots else None
        before_csv = None if "training_log.csv" in run.damaged else before_csv
        prefix = dqn.read_run_file(self.dir / run.models).get("prefix") or "CartPole-v1"
        expected = self.next_name(prefix)
        before = self.snapshot()
        done = self.command(["train", "--resume", str(target), "--total-steps", str(budget), "--quiet", *extra])
        after = self.snapshot()
        self.ended(done, {0, 2})
        went = self.how_it_went(done)
        self.say(kind="outcome", outcome=went, allowed=sorted(allowed))
        assert went in allowed, f"{done.argv}: {went}, but the model allows {sorted(allowed)}: {done.out[:1]}"
        if went == "refused":  # one line, and nothing written
            self.only_changed(before, after, [], done)
        elif went == "in place":
            self.only_changed(before, after, [run.models, run.plots], done)
            self.kept_its_checkpoints(before, after, run)
            self.went_on_in_place(run, checkpoint, done, before_csv, saved, budget)
        else:
            new = self.made_a_new_run(done, saved, expected)
            self.only_changed(before, after, [new.models, new.plots], done)

    # ---- Rules -------------------------------------------------------------------------------------------------
    @initialize()
    def first_run(self):
        self.begin("first_run")
        self.train_new(None, 0)
        self.end()

    @rule(name=st.sampled_from([None, None, "alpha", "b.2"]), seed=st.integers(0, 2))
    def train(self, name, seed):
        self.begin("train", name=name, seed=seed)
        self.train_new(name, seed)
        self.end()

    def train_new(self, name, seed):
        expected = self.next_name(name or "CartPole-v1")
        before = self.snapshot()
        done = self.command(["train", *NEW, "--seed", str(seed), *(["--name", name] if name else [])])
        after = self.snapshot()
        self.ended(done, {0})
        assert done.out[-2].startswith(f"done: {expected}, "), (expected, done.out)
        run = self.add_run(expected)
        self.only_changed(before, after, [run.models, run.plots], done)
        self.whole(run.models, run.plots)

    @precondition(lambda self: self.homes())
    @rule(pick=st.integers(0, 10**6), how=st.sampled_from(["folder", "latest", "state", "absolute folder"]))
    def resume_in_place(self, pick, how):
        run = self.homes()[pick % len(self.homes())]
        self.begin("resume_in_place", run=run, how=how)
        target = {
            "folder": run.models,
            "latest": run.models / run.latest,
            "absolute folder": self.dir / run.models,
            "state": run.models / state_name(run.latest),
        }[how]
        self.resume(run, target, run.latest, by_folder="folder" in how)
        self.end()

    @precondition(lambda self: self.runs)
    @rule(pick=st.integers(0, 10**6), which=st.integers(0, 10**6), as_state=st.booleans())
    def resume_older(self, pick, which, as_state):
        """From an older checkpoint or best.keras: a new run (refused, where the machine damaged that file)."""
        run = self.runs[pick % len(self.runs)]
        folder = self.dir / run.models
        older = sorted(p.name for p in folder.glob("*.keras") if p.name != run.latest)
        self.begin("resume_older", run=run, choices=older)
        if older:
            checkpoint = older[which % len(older)]
            target = run.models / (state_name(checkpoint) if as_state else checkpoint)
            self.resume(run, target, checkpoint, by_folder=False)
        self.end()

    @precondition(lambda self: self.away())
    @rule(pick=st.integers(0, 10**6), how=st.sampled_from(["folder", "latest"]), absolute=st.booleans())
    def resume_away(self, pick, how, absolute):
        """A copied or moved run's folder, or its latest: a new run, and the source stays as it is."""
        run = self.away()[pick % len(self.away())]
        self.begin("resume_away", run=run, how=how, absolute=absolute)
        target = run.models if how == "folder" else run.models / run.latest
        self.resume(run, self.dir / target if absolute else target, run.latest, by_folder=how == "folder")
        self.end()

    @rule(
        kind=st.sampled_from(["new", "resume"]),
        pick=st.integers(0, 10**6),
        sig=st.sampled_from(SIGNALS),
        delay=st.floats(0.0, 20.0),
    )
    def interrupt(self, kind, pick, sig, delay):
        """A training command stopped by a signal after `delay` seconds: 128 + the signal, everything saved and the
        line that continues it; or, before the handler is set, killed with nothing of a run left behind."""
        runs = self.pristine()
        run = runs[pick % len(runs)] if kind == "resume" and runs else None
        self.begin("interrupt", starts=kind if run else "new", run=run, signal=sig.name, delay=round(delay, 2))
        if run is None:
            expected, saved, before_csv = self.next_name("CartPole-v1"), None, None
            argv = ["train", *LONG]
        else:
            expected, saved = None, self.checkpoint_rows(run.models / run.latest)
            before_csv = csv_rows(self.dir / run.plots / "training_log.csv")
            budget = self.budget(run.models / run.latest) + 2400
            argv = [
                "train",
                "--resume",
                str(run.models),
                "--total-steps",
                str(budget),
                "--checkpoint-every",
                "5",
                "--quiet",
            ]
        before = self.snapshot()
        process, started = self.start(argv)
        time.sleep(delay)
        process.send_signal(sig)
        done = self.collect(process, argv, started)
        after = self.snapshot()
        roots = [run.models, run.plots] if run else [Path("models") / expected, Path("plots") / expected]
        self.only_changed(before, after, roots, done)
        wrote = bool(self.changed(before, after))
        if done.rc < 0 or (done.rc == 130 and not any(line.startswith("stopped by") for line in done.out)):
            # Before the run's handler is set (Ctrl-C: exit 130 in silence; SIGTERM and SIGHUP: their default, which
            # ends the process), or after it is gone again, as the process exits. Never a traceback. In the first
            # milliseconds, before Python's own handler is set, SIGINT's default ends the process too (found by the
            # long run: -2 after 2 ms), which a shell shows as 130 as well.
            assert done.rc in ({130, -sig} if sig == signal.SIGINT else {-sig}), (done.rc, done.stderr[-2000:])
            traceback = "Traceback" in done.stderr
            assert not traceback, done.stderr[-3000:]
            self.say(
                kind="observation",
                what="signal outside the script's handler",
                rc=done.rc,
                wrote=wrote,
                traceback=traceback,
                finished=any(line.startswith("done: ") for line in done.out),
            )
            if wrote:  # what it wrote is whole
                assert any(line.startswith("done: ") for line in done.out), (done.out, done.stderr[-2000:])
                self.whole(*roots)
                if run is None:
                    self.add_run(expected)
                else:
                    self.refresh(run)
            self.end()
            return
        self.ended(done, {0, 128 + sig})
        if done.rc == 128 + sig:
            assert done.out[-2].startswith(f"stopped by {sig.name}: saved "), done.out
            assert done.out[-1].startswith("continue with: "), done.out
            latest = Path(shlex.split(done.out[-1])[-1])
        if run is None:
            if done.rc == 0:
                assert done.out[-2].startswith(f"done: {expected}, "), done.out
            new = self.add_run(expected)
            self.whole(new.models, new.plots)
            if done.rc:
                assert (self.dir / latest).resolve() == self.dir / new.models / new.latest, (latest, new.latest)
        else:
            assert self.how_it_went(done) == "in place", done.out
            self.kept_its_checkpoints(before, after, run)
            self.went_on_in_place(run, done.out[0].rsplit(" at ", 1)[1], done, before_csv, saved, budget)
            if done.rc:
                assert (self.dir / latest).resolve() == self.dir / run.models / run.latest, (latest, run.latest)
        self.end()

    @precondition(lambda self: self.runs)
    @rule(pick=st.integers(0, 10**6), where=st.sampled_from(["elsewhere", "models"]), plots_too=st.booleans())
    def copy_run(self, pick, where, plots_too):
        """cp -r of a run's models folder (and its plots folder): a copy resumes as a new run."""
        run = self.runs[pick % len(self.runs)]
        k = next(self.names)
        if where == "elsewhere":
            models, plots = Path("elsewhere") / f"copy{k}" / run.models.name, Path("elsewhere") / f"copy{k}" / "plots"
        else:
            models, plots = Path("models") / f"{run.models.name}-copy{k}", Path("plots") / f"{run.models.name}-copy{k}"
        self.begin("copy_run", run=run, to=models, plots_too=plots_too)
        shutil.copytree(self.dir / run.models, self.dir / models)
        if plots_too and run.plots and (self.dir / run.plots).is_dir():
            shutil.copytree(self.dir / run.plots, self.dir / plots)
        self.runs.append(Run(f"copy{k}", models, None, False, run.latest, dict(run.damaged)))
        self.end()

    @precondition(lambda self: self.runs)
    @rule(pick=st.integers(0, 10**6), plots_too=st.booleans(), back=st.booleans())
    def move_run(self, pick, plots_too, back):
        """mv of a run's models folder (and its plots folder) elsewhere, or back home where that is free."""
        if back:
            runs = [r for r in self.runs if r.away_from and not any((self.dir / p).exists() for p in r.away_from if p)]
        else:
            runs = [r for r in self.homes() if r.label == r.models.name]  # a run, not a copy
        if not runs:
            self.begin("move_run", nothing="to move")
            self.end()
            return
        run = runs[pick % len(runs)]
        if back:
            self.begin("move_run", run=run, back_to=run.away_from)
            models, plots = run.away_from
            shutil.move(self.dir / run.models, self.dir / models)
            if run.plots != plots:
                shutil.move(self.dir / run.plots, self.dir / plots)
            run.models, run.plots, run.away_from, run.home = models, plots, None, True
        else:
            k = next(self.names)
            models = Path("elsewhere") / f"moved{k}" / run.models.name
            plots = Path("elsewhere") / f"moved{k}" / "plots" if plots_too else run.plots
            self.begin("move_run", run=run, to=models, plots_to=plots)
            (self.dir / models.parent).mkdir(parents=True)
            shutil.move(self.dir / run.models, self.dir / models)
            if plots_too:
                shutil.move(self.dir / run.plots, self.dir / plots)
            run.away_from, run.models, run.plots, run.home = (run.models, run.plots), models, plots, False
        self.end()

    @precondition(lambda self: self.runs)
    @rule(
        pick=st.integers(0, 10**6),
        what_file=st.sampled_from(
            ["latest", "latest state", "older", "older state", "best", "best state", "run.json", "csv", "owner"]
        ),
        how=st.sampled_from(["delete", "truncate"]),
    )
    def damage(self, pick, what_file, how):
        """rm, or a copy cut short, of one of a run's files."""
        run = self.runs[pick % len(self.runs)]
        folder = self.dir / run.models
        older = sorted(p.name for p in folder.glob("episode_*.keras") if p.name != run.latest)
        name = {
            "latest": run.latest,
            "older": older[pick % len(older)] if older else None,
            "best": "best.keras",
            "run.json": "run.json",
            "csv": "training_log.csv",
            "owner": dqn.OWNER,  # a plots folder restored without its dotfiles (cp backup/* plots/RUN)
        }.get(what_file.removesuffix(" state"))
        name = state_name(name) if name and what_file.endswith(" state") else name
        in_plots = name in ("training_log.csv", dqn.OWNER)
        path = (self.dir / run.plots if in_plots and run.plots else folder) / (name or "")
        self.begin("damage", run=run, file=path.relative_to(self.dir) if name else None, how=how)
        if name and path.is_file() and (not in_plots or run.plots):
            if how == "delete":
                path.unlink()
            else:
                data = path.read_bytes()
                path.write_bytes(data[: len(data) // 2])
            run.damaged[name] = sha(path) if path.exists() else None
        self.end()

    @precondition(lambda self: self.runs)
    @rule(
        pick=st.integers(0, 10**6),
        what=st.sampled_from(["best", "latest", "folder"]),
        to=st.sampled_from(["new", "existing gif", "not a gif"]),
    )
    def play_gif(self, pick, what, to):
        """play --gif to a path outside every run: a new file, a GIF it replaces, or a file that is no GIF (refused)."""
        run = self.runs[pick % len(self.runs)]
        source, checkpoint = self.play_source(run, what)
        if to == "existing gif" and self.gifs:
            gif = self.gifs[pick % len(self.gifs)]
        elif to == "not a gif":
            gif = Path("gifs") / "notes.txt"
        else:
            gif = Path("gifs") / f"agent{next(self.names)}.gif"
        self.begin("play_gif", run=run, source=source, gif=gif)
        plays = (self.dir / checkpoint).is_file() and checkpoint.name not in run.damaged
        before = self.snapshot()
        done = self.command(["play", str(source), *PLAY, "--gif", str(gif)])
        after = self.snapshot()
        if to == "not a gif":
            self.ended(done, {2})
            assert "is a file that is not a GIF" in done.err[0], done.err
            self.only_changed(before, after, [], done)
        else:
            self.ended(done, {0} if plays else {2})
            self.only_changed(before, after, [gif] if plays else [], done)
            if plays:
                assert re.fullmatch(rf"wrote {re.escape(str(gif))}: the first episode, \d+ steps", done.out[-1])
                with Image.open(self.dir / gif) as image:
                    assert image.format == "GIF" and image.n_frames >= 1
                self.gifs.append(gif) if gif not in self.gifs else None
        self.end()

    @precondition(lambda self: self.runs)
    @rule(
        pick=st.integers(0, 10**6),
        what=st.sampled_from(["best", "latest", "folder"]),
        into=st.sampled_from(["models new", "plots new", "models file", "plots file"]),
    )
    def play_gif_inside(self, pick, what, into):
        """play --gif into a run's folder (one its run.json or .owner marks): refused, exit 2, nothing touched."""
        run = self.runs[pick % len(self.runs)]
        source, _ = self.play_source(run, what)
        marked = [run.models] if (self.dir / run.models / "run.json").exists() else []
        marked += [run.plots] if run.plots and (self.dir / run.plots / dqn.OWNER).exists() else []
        folder = next((f for f in marked if f == (run.plots if into.startswith("plots") else run.models)), None)
        folder = folder or (marked[0] if marked else None)
        if folder is None:
            self.begin("play_gif_inside", run=run, nothing="no folder of it is marked as a run's")
            self.end()
            return
        files = sorted(p.name for p in (self.dir / folder).iterdir() if p.is_file() and not p.name.startswith("."))
        gif = folder / (files[pick % len(files)] if into.endswith("file") and files else "agent.gif")
        self.begin("play_gif_inside", run=run, source=source, gif=gif)
        before = self.snapshot()
        done = self.command(["play", str(source), *PLAY, "--gif", str(gif)])
        self.ended(done, {2})
        assert "lies in a run's folder" in done.err[0] or "is a file that is not a GIF" in done.err[0], done.err
        self.only_changed(before, self.snapshot(), [], done)
        self.end()

    def play_source(self, run: Run, what: str) -> tuple[Path, Path]:
        """The argument `play` gets, and the .keras file it means."""
        if what == "folder":
            return run.models, run.models / "best.keras"
        checkpoint = run.models / ("best.keras" if what == "best" else run.latest)
        return checkpoint, checkpoint

    @precondition(lambda self: self.pristine())
    @rule(
        pick=st.integers(0, 10**6),
        pair=st.sampled_from(
            [
                ("folder", "folder"),
                ("latest", "folder"),
                ("folder", "older"),
                ("older", "older"),
                ("folder", "new"),
                ("new", "new"),
            ]
        ),
        stagger=st.floats(0.0, 3.0),
    )
    def two_at_once(self, pick, pair, stagger):
        """Two commands started together on one run: each ends as one of its own would, at most one resumes the
        run in place, and the run's files are whole afterwards."""
        run = self.pristine()[pick % len(self.pristine())]
        older = sorted(  # the older checkpoints the machine left whole: a damaged one is resume_older's case
            p.name
            for p in (self.dir / run.models).glob("*.keras")
            if p.name != run.latest and not {p.name, state_name(p.name)} & run.damaged.keys()
        )
        pair = tuple("folder" if kind == "older" and not older else kind for kind in pair)
        self.begin("two_at_once", run=run, pair=pair, stagger=round(stagger, 2))
        budget, saved = self.budget(run.models / run.latest), self.checkpoint_rows(run.models / run.latest)
        before_csv = csv_rows(self.dir / run.plots / "training_log.csv")
        prefix = dqn.read_run_file(self.dir / run.models)["prefix"]
        commands = []
        for i, kind in enumerate(pair):
            if kind == "new":
                argv = ["train", *NEW, "--name", prefix]
            else:
                checkpoint = older[(pick + i) % len(older)] if kind == "older" else run.latest
                target = run.models if kind == "folder" else run.models / checkpoint
                argv = [
                    "train",
                    "--resume",
                    str(target),
                    "--total-steps",
                    str(self.budget(run.models / checkpoint)),
                    "--quiet",
                ]
            commands.append((kind, argv))
        before = self.snapshot()
        started = []
        for i, (_, argv) in enumerate(commands):
            started.append(self.start(argv))
            time.sleep(stagger if i == 0 else 0)
        dones = [self.collect(process, argv, t) for (process, t), (_, argv) in zip(started, commands)]
        after = self.snapshot()
        ways, roots = [], []
        for (kind, _), done in zip(commands, dones):
            self.ended(done, {0} if kind in ("new", "older") else {0, 2})
            if kind == "new":
                name = done.out[-2].removeprefix("done: ").split(",")[0]
                assert re.fullmatch(re.escape(prefix) + r"_\d+", name) and Path("models") / name not in roots, name
                new = self.add_run(name)
                self.whole(new.models, new.plots)
                roots += [new.models, new.plots]
                ways.append("new")
                continue
            went = self.how_it_went(done)
            ways.append(went)
            if went == "refused":
                assert "is in use by another command" in done.err[0], done.err
            elif went == "in place":
                roots += [run.models, run.plots]
            else:
                new = self.made_a_new_run(done, None, None)
                assert new.models not in roots, (new, roots)
                roots += [new.models, new.plots]
        self.say(kind="outcome", outcomes=ways)
        assert ways.count("in place") <= 1, f"two commands resumed {run} in place at once: {ways}"
        if all(kind in ("folder", "latest") for kind in pair):  # one of them had the run, the other waited or forked
            assert ways.count("in place") == 1, ways
        assert ways.count("refused") <= 1 and ("refused" not in ways or "in place" in ways), ways
        self.only_changed(before, after, roots, dones)
        self.kept_its_checkpoints(before, after, run)
        latest = run.latest
        for done, went in zip(dones, ways):
            if went == "in place":
                self.went_on_in_place(run, latest, done, before_csv, saved, budget)
        self.whole(run.models, run.plots)
        self.end()

    # ---- After every step --------------------------------------------------------------------------------------
    @invariant()
    def runs_at_home_are_whole(self):
        """Every run at home that the machine left alone: run.json, its latest checkpoint and its CSV agree."""
        for run in self.pristine():
            record = self.whole(run.models, run.plots, load=False)
            assert dqn.read_run_file(self.dir / run.models)["latest"] == run.latest, run
            assert record["env_steps"] > 0 or record["episodes"] == 0, run

    def teardown(self):
        if self.passed or not KEEP:
            shutil.rmtree(self.dir, ignore_errors=True)
        else:
            print(f"kept the failing sequence's folder: {self.dir}")
        self.say(kind="end", steps=self.step, passed=self.passed)


CommandSequences.TestCase.settings = settings(
    max_examples=EXAMPLES,
    stateful_step_count=STEPS,
    deadline=None,
    derandomize=True,  # the same sequences every time (DQN_SEQUENCE_SEED draws others)
    database=None,  # nothing written into the repository
    phases=[Phase.explicit, Phase.generate, *([Phase.shrink] if SHRINK else [])],
    suppress_health_check=list(HealthCheck),
)
if SEED:
    hypothesis_seed(int(SEED))(CommandSequences)
TestCommandSequences = CommandSequences.TestCase
