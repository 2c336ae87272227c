"""Command sequences as a user types them (issues 38 and 43, item 4): a Hypothesis state machine whose every rule is
one real `python dqn_cartpole.py ...` command (or a user's cp, mv, rm, ln -s, cd, a file written over with garbage)
in a folder of its own, checked after each step against a model of which runs exist, where they are and which of
their files were damaged.

    DQN_SEQUENCE_STEPS=40 DQN_SEQUENCE_EXAMPLES=8 taskset -c 1 python -m pytest -q tests/test_sequences.py

What it draws: new runs in the default roots, in --models-dir/--plots-dir roots, through a symlinked root, with
--tensorboard, from a working folder inside a run (refused); resumes by folder, checkpoint, state file, absolute
path, a symlink, and from inside the run's folder by a relative path, in place or forked into given roots; the
output through pipes (the bar on or --quiet), a pseudo-terminal, `| head -c N`, `| tee` killed, stdout or stderr
or both closed; signals (one, two, or a burst every 2 ms) to the script or to its whole process group; copies
(while nothing runs, and while a run trains), moves (to the same name elsewhere, to new names, back), files
deleted, halved, overwritten with random bytes, run.json of a wrong type, .owner written with a newline; and
`play --gif` to a new file, a GIF, a text file, a FIFO, a device node, a folder and into a run's folders.

DQN_SEQUENCE_STEPS (steps per sequence, the first command included) and DQN_SEQUENCE_EXAMPLES (sequences) set the
length; the defaults (two sequences of at most three steps, beside test_tour, one fixed sequence that draws each
kind of step once) keep this file to about three minutes. Hypothesis stops a sequence early at random (about six
steps on average at DQN_SEQUENCE_STEPS=25): count the steps a long run made in its log. DQN_SEQUENCE_SEED=N draws
other sequences than the fixed ones, DQN_SEQUENCE_LOG=FILE appends one JSON line per step, DQN_SEQUENCE_KEEP=1 keeps
a failing sequence's folder, DQN_SEQUENCE_SHRINK=1 lets Hypothesis shrink a failure (each try reruns its commands:
slow), DQN_SEQUENCE_KNOWN=late-signal notes a known defect instead of failing on it, so that a long run goes on."""

import csv
import dataclasses
import fcntl
import hashlib
import itertools
import json
import os
import pty
import re
import shlex
import shutil
import signal
import stat
import struct
import subprocess
import sys
import tempfile
import termios
import threading
import time
from pathlib import Path

from conftest import SCRIPT, TINY, hashes, headless_env
from hypothesis import HealthCheck, Phase, settings
from hypothesis import seed as hypothesis_seed
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, precondition, rule
from PIL import Image

import dqn_cartpole as dqn

STEPS = int(os.environ.get("DQN_SEQUENCE_STEPS", "3"))
EXAMPLES = int(os.environ.get("DQN_SEQUENCE_EXAMPLES", "2"))
SEED = os.environ.get("DQN_SEQUENCE_SEED")
LOG = os.environ.get("DQN_SEQUENCE_LOG")
KEEP = os.environ.get("DQN_SEQUENCE_KEEP") == "1"
SHRINK = os.environ.get("DQN_SEQUENCE_SHRINK") == "1"
KNOWN = set(filter(None, os.environ.get("DQN_SEQUENCE_KNOWN", "").split(",")))  # defects to note, not fail on

TIMEOUT = 240  # seconds, for any one command
EXIT_CODES = {0, 1, 2, 129, 130, 143}  # done, a save failed, bad input, stopped by SIGHUP, SIGINT, SIGTERM
SIGNALS = [signal.SIGINT, signal.SIGTERM, signal.SIGHUP]
EARLY = 1.0  # seconds: a signal sent before this may land before the script's handler is set (Python's start)
NEW = [*TINY, "--no-early-stop", "--confirm-episodes", "5"]  # a tiny run that never stops early: resumable
LONG = [*NEW, "--total-steps", "4000", "--checkpoint-every", "5"]  # one to interrupt
MORE = 800  # the env steps each resume trains on past its checkpoint
PLAY = ["--episodes", "1", "--max-steps", "60"]
ORDER = itertools.count(1)  # sequences, across the whole session (for the log)
# Where a command's output goes: "pipes" (read to the end), "pty" (stdout and stderr one pseudo-terminal), "head"
# (`2>&1 | head -c N`), "tee killed" (`2>&1 | tee`, tee killed while the command runs), or a stream closed at start
# (`>&-`, `2>&-`, both). Only the first two let the machine read every line; with the others it judges the files.
SEEN = ["pipes", "pty"]
OUTPUTS = [*SEEN, "head", "tee killed", "no stdout", "no stderr", "closed"]
CLOSES = {"no stdout": (1,), "no stderr": (2,), "closed": (1, 2)}
BAR = re.compile(r"\d+%\||\d+(\.\d+)?(step|it)/s|s/(step|it)\]|\|\s*\d+/\d+\s*\[")  # a tqdm bar's text
# At most this many of a rule in one sequence: Hypothesis's first, simplest sequence repeats the first rule that
# can run (copy_run) to its end; capped, it walks on through the others instead. A rule called by hand (the tour)
# is not held to it.
CAPS = {"copy_run": 4, "copy_while_training": 2, "damage": 5, "full_disk": 2, "move_run": 4, "play_gif": 5}
CAPS |= {"play_gif_inside": 3, "resume_away": 4, "resume_in_place": 5, "resume_inside": 4, "resume_older": 5}
CAPS |= {"interrupt": 6, "two_at_once": 3}  # train has none: there is always one rule to draw
WRONG_TYPES = [  # run.json that is JSON, but not a run's
    lambda info: {**info, "latest": 5},
    lambda info: {**info, "folder": 3},
    lambda info: {**info, "plots": ["plots"]},
    lambda info: {**info, "prefix": {"a": 1}},
    lambda info: [info],
    lambda info: "run",
    lambda info: None,
]


@dataclasses.dataclass
class Run:
    """A run's models folder as the machine believes it is: where its folders are now (real paths, relative to the
    machine's folder), whether it is at home there (its run.json names it), the checkpoint its run.json names as
    the latest, and the files the machine damaged."""

    label: str  # its name, or copyK for a copy
    models: Path
    plots: Path | None  # its plots folder, where it has one (not a copy's)
    home: bool
    latest: str | None = None
    damaged: dict = dataclasses.field(default_factory=dict)  # file name -> its SHA-256 once damaged (None: deleted)
    away_from: tuple | None = None  # a moved run: the (models, plots) it was moved from
    copy: bool = False
    torn: bool = False  # copied while a command trained it: any of its files may be missing or from two saves

    def __repr__(self):
        return f"{self.label}@{self.models}"


@dataclasses.dataclass
class Done:
    argv: list
    rc: int
    out: list  # the lines the machine saw on stdout (all of them only where seen_out)
    err: list
    stderr: str  # everything the machine saw, both streams
    seconds: float
    seen_out: bool = True
    seen_err: bool = True


@dataclasses.dataclass
class Command:
    argv: list
    output: str
    process: subprocess.Popen
    started: float
    cwd: Path
    others: list  # head or tee
    readers: list  # (thread, chunks) per stream read
    pgid: int


def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def csv_rows(path: Path) -> list[dict] | None:
    if not path.is_file():
        return None
    try:
        with open(path, newline="") as f:
            return list(csv.DictReader(f))
    except (UnicodeDecodeError, csv.Error):  # random bytes the machine wrote over it
        return None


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


def in_a_run(path: Path) -> Path | None:
    """The run folder (run.json or .owner in it) at or above `path` (or its first ancestor that exists)."""
    real = path.resolve()
    return next((p for p in (real, *real.parents) if (p / "run.json").exists() or (p / dqn.OWNER).exists()), None)


def lines(text: str) -> list[str]:
    """What a reader sees: each line as its last carriage return left it, without the progress bar's lines."""
    seen = (part.split("\r")[-1].strip() for part in text.replace("\r\n", "\n").split("\n"))
    return [line for line in seen if line and not BAR.search(line)]


def read_all(stream, chunks: list) -> threading.Thread:
    def read():
        while True:
            try:
                data = os.read(stream if isinstance(stream, int) else stream.fileno(), 65536)
            except OSError:  # a pseudo-terminal whose last writer is gone: EIO
                break
            if not data:
                break
            chunks.append(data)

    thread = threading.Thread(target=read, daemon=True)
    thread.start()
    return thread


def text(chunks: list) -> str:
    return b"".join(chunks).decode("utf-8", "replace")


class CommandSequences(RuleBasedStateMachine):
    def __init__(self):
        super().__init__()
        self.dir = Path(tempfile.mkdtemp(prefix="dqn-sequence-")).resolve()
        (self.dir / "gifs").mkdir()
        (self.dir / "gifs" / "notes.txt").write_text("not a GIF\n")  # a file --gif must refuse to replace
        (self.dir / "real").mkdir()
        (self.dir / "linked").symlink_to(self.dir / "real")  # a root through a symlink: linked/models
        self.runs: list[Run] = []
        self.gifs: list[Path] = []
        self.verified: set = set()  # (path, sha) of checkpoints that loaded whole
        self.mounts: list[Path] = []  # small tmpfs disks, unmounted at the end
        self.counts: dict[str, int] = {}  # steps of each rule so far
        self.names = itertools.count(1)
        self.sequence, self.step, self.passed = next(ORDER), 0, True
        self.say(kind="sequence", folder=str(self.dir), seed=SEED, pid=os.getpid())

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
        self.counts[rule_name] = self.counts.get(rule_name, 0) + 1
        self.passed = False  # until the step's checks pass
        self.say(kind="step", rule=rule_name, **{k: str(v) for k, v in fields.items()})

    def end(self):
        self.passed = True

    def room(self, rule_name: str) -> bool:
        return self.counts.get(rule_name, 0) < CAPS[rule_name]

    def rel(self, path: Path) -> Path:
        """A real path inside the machine's folder, relative to it."""
        return path.resolve().relative_to(self.dir)

    def start(self, argv: list[str], output: str = "pipes", cwd: Path = Path("."), head: int = 300) -> Command:
        where = self.dir / cwd
        self.say(kind="command", command=shlex.join(["python", "dqn_cartpole.py", *argv]), output=output, cwd=str(cwd))
        closes = CLOSES.get(output, ())

        def child():
            terminal_signals()
            for fd in closes:
                os.close(fd)

        common = dict(cwd=where, env=headless_env(), preexec_fn=child, stdin=subprocess.DEVNULL)
        command = [sys.executable, str(SCRIPT), *argv]
        others, readers = [], []
        if output in ("head", "tee killed"):  # PYTHON SCRIPT ... 2>&1 | head -c N (or | tee), one process group
            reader = ["head", "-c", str(head)] if output == "head" else ["tee"]
            other = subprocess.Popen(
                reader, stdin=subprocess.PIPE, stdout=subprocess.PIPE, process_group=0, preexec_fn=terminal_signals
            )
            process = subprocess.Popen(
                command, stdout=other.stdin, stderr=subprocess.STDOUT, process_group=other.pid, **common
            )
            other.stdin.close()
            chunks = []
            readers.append((read_all(other.stdout, chunks), chunks))
            others.append(other)
            pgid = other.pid
        elif output == "pty":
            master, slave = pty.openpty()
            fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))
            process = subprocess.Popen(command, stdout=slave, stderr=slave, process_group=0, **common)
            os.close(slave)
            chunks = []
            readers.append((read_all(master, chunks), chunks))
            others.append(master)
            pgid = process.pid
        else:
            pipes = {name: None if fd in closes else subprocess.PIPE for name, fd in (("stdout", 1), ("stderr", 2))}
            process = subprocess.Popen(command, **pipes, process_group=0, **common)
            for stream in (process.stdout, process.stderr):
                chunks = []
                readers.append((read_all(stream, chunks) if stream else None, chunks))
            pgid = process.pid
        return Command(argv, output, process, time.monotonic(), where, others, readers, pgid)

    def collect(self, cmd: Command) -> Done:
        try:
            cmd.process.wait(timeout=max(1.0, TIMEOUT - (time.monotonic() - cmd.started)))
        except subprocess.TimeoutExpired:
            cmd.process.kill()
            cmd.process.wait()
            raise AssertionError(f"{shlex.join(cmd.argv)} ran past {TIMEOUT} s") from None
        seconds = time.monotonic() - cmd.started
        for other in cmd.others:
            if isinstance(other, subprocess.Popen):
                try:
                    other.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    other.kill()
                    other.wait()
        for thread, _ in cmd.readers:
            thread and thread.join(timeout=30)
        for other in cmd.others:
            if isinstance(other, int):
                os.close(other)
            else:
                other.stdout.close()
        texts = [text(chunks) for _, chunks in cmd.readers]
        if cmd.output in SEEN and cmd.output != "pty":
            out, err, seen = lines(texts[0]), lines(texts[1]), (True, True)
        elif cmd.output == "pty":
            out = err = lines(texts[0])
            seen = (True, True)
        elif cmd.output in CLOSES:
            out, err = lines(texts[0]), lines(texts[1])
            seen = (1 not in CLOSES[cmd.output], 2 not in CLOSES[cmd.output])
        else:
            out, err, seen = lines(texts[0]), [], (False, False)
        done = Done(cmd.argv, cmd.process.returncode, out, err, "\n".join(texts), seconds, *seen)
        self.say(
            kind="result",
            command=shlex.join(cmd.argv),
            output=cmd.output,
            rc=done.rc,
            seconds=round(done.seconds, 1),
            stdout=done.out[:2] + ["..."] * (len(done.out) > 4) + done.out[-2:] * (len(done.out) > 2),
            stderr=done.stderr[-1500:] if done.rc else "",
        )
        return done

    def command(self, argv: list[str], output: str = "pipes", cwd: Path = Path("."), head: int = 300) -> Done:
        cmd = self.start(argv, output, cwd, head)
        if output == "tee killed":
            threading.Timer(head / 100, lambda: cmd.others[0].poll() is None and cmd.others[0].kill()).start()
        return self.collect(cmd)

    def ended(self, done: Done, expected: set[int]):
        """The exit code the rule expects (one of the script's), and never a traceback."""
        assert done.rc in EXIT_CODES, (done.rc, done.argv, done.stderr[-3000:])
        assert done.rc in expected, f"exit {done.rc}, expected {sorted(expected)}: {done.argv}\n{done.stderr[-3000:]}"
        assert "Traceback" not in done.stderr and "Exception ignored" not in done.stderr, done.stderr[-3000:]
        if done.rc == 2 and done.seen_err:
            assert len(done.err) == 1 and done.err[0].startswith("error: "), done.err

    def snapshot(self) -> dict:
        return hashes(self.dir)

    def changed(self, before: dict, after: dict) -> set[Path]:
        return {p for p in before.keys() | after.keys() if before.get(p, 0) != after.get(p, 0)}

    def only_changed(self, before: dict, after: dict, roots, done: Done | list):
        """Nothing changed or appeared but under `roots` (and the roots of new runs, where they are new)."""
        roots = [(self.dir / r).resolve() for r in roots]
        roots += [p for r in roots for p in r.parents if p not in before and self.dir in p.parents]  # made for them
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

    def loads(self, checkpoint: Path):
        """A checkpoint and its state whole: the network loads, and it is the one its state was saved with."""
        key = (checkpoint, sha(checkpoint), sha(checkpoint.with_name(state_name(checkpoint.name))))
        if key not in self.verified:
            dqn.Checkpoint.read(checkpoint).load_weights()
            self.verified.add(key)

    def whole(self, models: Path, plots: Path, load=True) -> dict:
        """A run's files, whole and consistent: run.json names the folders and a latest checkpoint that loads, the
        CSV is the log saved in that checkpoint, the plot exists, no temporary file is left, best.keras and its
        state are both there and load, or neither is. Its latest's record."""
        m, p = self.dir / models, self.dir / plots
        info = dqn.read_run_file(m)
        assert info.get("folder") == str(m.resolve()) and info.get("plots") == str(p.resolve()), (models, info)
        assert info.get("latest"), (models, info)
        latest = m / info["latest"]
        record = dqn.read_state(latest)[1]
        if load:
            self.loads(latest)
        rows = csv_rows(p / "training_log.csv")
        assert rows == as_csv(record["log"]["rows"]), f"{plots}'s CSV is not {latest.name}'s log"
        assert (p / "rewards.png").is_file() and (p / dqn.OWNER).read_text().strip() == str(m.resolve())
        files = [f.name for f in (*m.iterdir(), *p.iterdir())]
        left = [name for name in files if name.startswith(".") and name not in (".lock", dqn.OWNER)]
        assert not left, f"temporary files left in {models} or {plots}: {left}"
        best = m / "best.keras"
        assert best.is_file() == (m / "best.state.npz").is_file(), f"{models}: best.keras without its state"
        if best.is_file() and load:
            self.loads(best)
        if record["tensorboard"]:
            assert list(p.glob("events.out.tfevents.*")), f"{plots}: no TensorBoard events"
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

    def info(self, run: Run) -> dict | None:
        try:
            return dqn.read_run_file(self.dir / run.models)
        except ValueError:
            return None

    def next_name(self, prefix: str, roots=(Path("models"), Path("plots"))) -> str:
        """PREFIX_N, N one more than any number a folder in either root, or a plots folder's .owner, names."""
        pattern = re.compile(re.escape(prefix) + r"_(\d+)")
        names = []
        for root in roots:
            if (self.dir / root).is_dir():
                for p in (self.dir / root).iterdir():
                    owner = p / dqn.OWNER
                    names += [p.name, Path(owner.read_text(errors="replace").strip()).name if owner.is_file() else ""]
        taken = [int(m[1]) for name in names if (m := pattern.fullmatch(name))]
        return f"{prefix}_{max(taken, default=0) + 1}"

    def fork_roots(self, run: Run, cwd: Path, given) -> tuple[Path, Path]:
        """Where a new run made from `run`'s checkpoint goes: the roots given, else beside its source (the source's
        real parent folder; the parent of the plots folder its run.json records, where that exists, else
        ../plots beside it), else (no run.json) ./models and ./plots. Real, relative to the machine's folder."""
        here = self.dir / cwd
        info = self.info(run) or {}
        source = (self.dir / run.models).resolve()
        if given:
            roots = (here / given[0], here / given[1])
        elif not info:
            roots = (here / "models", here / "plots")
        else:
            recorded = Path(info["plots"]).parent if info.get("plots") else None
            roots = (source.parent, recorded if recorded and recorded.is_dir() else source.parent.parent / "plots")
        return tuple(self.rel(root) for root in roots)

    def add_run(self, models: Path, plots: Path) -> Run:
        run = Run(models.name, models, plots, True)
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

    def outcomes(self, run: Run, checkpoint: str, by_folder: bool, roots_refused: bool, given: bool) -> set[str]:
        """How a resume of `checkpoint` of `run` may end: in place, as a new run, or refused (exit 2). run.json
        deleted: a folder has no latest (refused), a checkpoint is a new run; run.json damaged: refused. A
        damaged checkpoint may work or be refused; a new run whose roots lie inside a run is refused."""
        if "run.json" in run.damaged and run.damaged["run.json"] is not None:
            return {"refused"}
        if "run.json" in run.damaged:
            base = "refused" if by_folder else "new run"
        else:
            at_home = run.home and checkpoint == run.latest and dqn.OWNER not in run.damaged and not given
            base = "in place" if at_home else "new run"
        base = "refused" if base == "new run" and roots_refused else base
        loose = {checkpoint, state_name(checkpoint)} & run.damaged.keys() or run.torn
        return {base, "refused"} if loose else {base}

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

    def continues(self, done: Done, models: Path, quiet: bool, cwd: Path):
        """The continue line: this Python and script, then `train [--quiet] --resume RUNFOLDER` (--quiet iff given)."""
        assert done.out[-1].startswith("continue with: "), done.out
        words = shlex.split(done.out[-1].removeprefix("continue with: "))
        here = self.dir / cwd
        assert (here / words[0]).resolve() == Path(sys.executable).resolve() and words[1] == str(SCRIPT), words
        assert words[2:-1] == ["train", *(["--quiet"] if quiet else []), "--resume"], (words, quiet)
        assert (here / words[-1]).resolve() == (self.dir / models).resolve(), (words[-1], models)

    def went_on_in_place(self, run: Run, checkpoint: str, done: Done, before_csv, saved_rows, budget: int) -> dict:
        if done.seen_out:
            assert done.out[0] == f"resuming {run.models.name} at {checkpoint}", done.out
        record = self.whole(run.models, run.plots)
        rows = without_wall(csv_rows(self.dir / run.plots / "training_log.csv"))
        if before_csv is not None:  # the CSV it had: its rows go on, a prefix of the new
            assert rows[: len(before_csv)] == without_wall(before_csv), f"{run}: the CSV did not go on from its rows"
        if saved_rows is not None:
            assert rows[: len(saved_rows)] == without_wall(saved_rows), f"{run}: the CSV is not {checkpoint}'s, on"
        if done.rc == 0:
            assert record["env_steps"] == budget, (record["env_steps"], budget)
            if done.seen_out:
                assert done.out[-2].startswith(f"done: {run.models.name}, "), done.out
        self.refresh(run)
        return record

    def made_a_new_run(self, done: Done, saved_rows, roots, name: str | None, cwd: Path) -> Run:
        found = re.search(r", so this resume is a new run, (\S+) \(", done.out[0])
        assert found, done.out[0]
        folder = self.rel(self.dir / cwd / found[1])
        assert folder.parent == roots[0], (done.out[0], roots)  # beside its source, or in the roots given
        if name is not None:
            assert folder.name == name, (done.out[0], name)
        plots = roots[1] / folder.name
        self.whole(folder, plots)
        rows = without_wall(csv_rows(self.dir / plots / "training_log.csv"))
        if saved_rows is not None:  # it starts with the CSV as it was at that checkpoint
            assert rows[: len(saved_rows)] == without_wall(saved_rows), f"{folder}: not the checkpoint's CSV, on"
        return self.add_run(folder, plots)

    def given_roots(self, where: str | None, cwd: Path = Path(".")) -> tuple | None:
        """--models-dir and --plots-dir as typed (relative to `cwd`): other roots, through a link, or inside a run."""
        if where is None:
            return None
        if where == "alt":
            return ("alt/models", "alt/plots")
        if where == "linked":
            return ("linked/models", "linked/plots")
        runs = [r for r in self.runs if (self.dir / r.models / "run.json").exists()]
        if not runs:
            return ("alt/models", "alt/plots")
        inside = os.path.relpath(self.dir / runs[0].models / "sub", self.dir / cwd)
        return (inside, "alt/plots") if where == "models in a run" else ("alt/models", inside)

    def refused_roots(self, roots) -> bool:
        return any(in_a_run(self.dir / root) for root in roots)

    def resume(self, run: Run, target: Path, checkpoint: str, by_folder: bool, output="pipes", quiet=True, **how):
        """`train --resume TARGET`, checked as the model says it must go (cwd: where it is typed, relative)."""
        cwd, given = how.get("cwd", Path(".")), how.get("given")
        roots = self.fork_roots(run, cwd, given)
        allowed = self.outcomes(run, checkpoint, by_folder, self.refused_roots(roots), bool(given))
        budget = self.budget(run.models / checkpoint)
        saved = self.checkpoint_rows(run.models / checkpoint)
        before_csv = csv_rows(self.dir / run.plots / "training_log.csv") if run.plots else None
        before_csv = None if "training_log.csv" in run.damaged else before_csv
        prefix = (self.info(run) or {}).get("prefix") or "CartPole-v1"
        expected = self.next_name(prefix, roots)
        argv = ["train", "--resume", str(target), "--total-steps", str(budget), *(["--quiet"] if quiet else [])]
        argv += ["--models-dir", given[0], "--plots-dir", given[1]] if given else []
        argv += ["--tensorboard"] if how.get("tensorboard") else []
        before = self.snapshot()
        done = self.command(argv, output, cwd)
        after = self.snapshot()
        self.ended(done, {0, 2})
        went = self.how_it_went(done)
        self.say(kind="outcome", outcome=went, allowed=sorted(allowed), roots=[str(r) for r in roots])
        assert went in allowed, f"{done.argv}: {went}, but the model allows {sorted(allowed)}: {done.out[:1]}"
        if went == "refused":  # one line, and nothing written
            self.only_changed(before, after, [], done)
        elif went == "in place":
            self.only_changed(before, after, [run.models, run.plots], done)
            self.kept_its_checkpoints(before, after, run)
            self.went_on_in_place(run, checkpoint, done, before_csv, saved, budget)
        else:
            new = self.made_a_new_run(done, saved, roots, expected, cwd)
            self.only_changed(before, after, [new.models, new.plots], done)

    # ---- Rules: new runs -----------------------------------------------------------------------------------------
    @initialize()
    def first_run(self):
        self.begin("first_run")
        self.train_new(None, 0, "pipes", True, None, False, False)
        self.end()

    @rule(
        name=st.sampled_from([None, None, "alpha", "b.2"]),
        seed=st.integers(0, 2),
        output=st.sampled_from(OUTPUTS),
        quiet=st.booleans(),
        roots=st.sampled_from([None, None, "alt", "linked", "models in a run", "plots in a run"]),
        tensorboard=st.booleans(),
        inside=st.booleans(),
    )
    def train(self, name, seed, output, quiet, roots, tensorboard, inside):
        """A new run, in the default roots or those given; from inside a run's folder, ./models is refused."""
        self.begin("train", name=name, seed=seed, output=output, quiet=quiet, roots=roots, tb=tensorboard, cd=inside)
        self.train_new(name, seed, output, quiet, roots, tensorboard, inside)
        self.end()

    def train_new(self, name, seed, output, quiet, where, tensorboard, inside):
        homes = [r for r in self.runs if (self.dir / r.models / "run.json").exists()]
        cwd = homes[seed % len(homes)].models if inside and homes else Path(".")
        given = self.given_roots(where, cwd)
        roots = tuple(self.rel(self.dir / cwd / r) for r in (given or ("models", "plots")))
        expected = self.next_name(name or "CartPole-v1", roots)
        argv = ["train", *[a for a in NEW if quiet or a != "--quiet"], "--seed", str(seed)]
        argv += (["--name", name] if name else []) + (["--tensorboard"] if tensorboard else [])
        argv += ["--models-dir", given[0], "--plots-dir", given[1]] if given else []
        before = self.snapshot()
        done = self.command(argv, output, cwd, head=37 * seed + 40)
        after = self.snapshot()
        if self.refused_roots(roots):
            self.ended(done, {2})
            self.only_changed(before, after, [], done)
            return
        self.ended(done, {0})
        if done.seen_out:
            assert done.out[-2].startswith(f"done: {expected}, "), (expected, done.out)
        run = self.add_run(roots[0] / expected, roots[1] / expected)
        self.only_changed(before, after, [run.models, run.plots], done)
        self.whole(run.models, run.plots)

    @precondition(lambda self: self.room("full_disk"))
    @rule(
        size=st.sampled_from([48, 160, 400, 1200]),
        quiet=st.booleans(),
        output=st.sampled_from(SEEN),
        fork=st.booleans(),
        pick=st.integers(0, 10**6),
    )
    def full_disk(self, size, quiet, output, fork, pick):
        """A new run (or a fork of a run at home, --tensorboard) whose roots are on a small disk (a tmpfs of `size`
        KiB) that fills: exit 1, the error in one line, and the continue line: `--resume RUN` where the run saved a
        checkpoint, else the command as typed, and the run's folders gone."""
        small = Path(f"small{next(self.names)}")
        (self.dir / small).mkdir()
        mount = ["mount", "-t", "tmpfs", "-o", f"size={size}k", "tmpfs", str(self.dir / small)]
        mounted = subprocess.run(mount, capture_output=True).returncode == 0
        self.begin("full_disk", size=size, quiet=quiet, output=output, mounted=mounted)
        if not mounted:  # not root, or no tmpfs here
            self.end()
            return
        self.mounts.append(self.dir / small)
        roots = (small / "models", small / "plots")
        source = self.pristine()[pick % len(self.pristine())] if fork and self.pristine() else None
        prefix = dqn.read_run_file(self.dir / source.models)["prefix"] if source else "CartPole-v1"
        name = self.next_name(prefix, roots)
        if source is None:
            argv = ["train", *[a for a in NEW if quiet or a != "--quiet"]]
        else:
            budget = str(self.budget(source.models / source.latest))
            argv = ["train", "--resume", str(source.models), "--total-steps", budget, "--tensorboard"]
            argv += ["--quiet"] if quiet else []
        argv += ["--models-dir", str(roots[0]), "--plots-dir", str(roots[1])]
        before = self.snapshot()
        done = self.command(argv, output)
        after = self.snapshot()
        self.ended(done, {0, 1, 2})
        self.only_changed(before, after, [small], done)
        models, plots = roots[0] / name, roots[1] / name
        if done.rc == 0:  # it fitted; not one of the machine's runs (a resume there would fill the disk)
            self.whole(models, plots)
        elif done.rc == 1:
            latest = (self.dir / models / "run.json").is_file() and dqn.read_run_file(self.dir / models).get("latest")
            if done.seen_err:
                assert any(line.startswith("error: could not write ") for line in done.err), done.err
            if latest:
                assert (self.dir / models / latest).is_file() and (self.dir / models / state_name(latest)).is_file()
                self.continues(done, models, quiet, Path("."))
            else:  # nothing saved: the command again, word for word, and no folder of the run left
                words = shlex.split(done.out[-1].removeprefix("continue with: "))
                assert done.out[-1].startswith("continue with: ") and words[2:] == argv, (done.out[-1:], argv)
                left = [str(p) for p in (models, plots) if (self.dir / p).exists()]
                assert not left, f"a run that saved nothing left its folders: {left}"
        self.end()

    # ---- Rules: resumes --------------------------------------------------------------------------------------------
    @precondition(lambda self: self.homes() and self.room("resume_in_place"))
    @rule(
        pick=st.integers(0, 10**6),
        how=st.sampled_from(["folder", "latest", "state", "absolute folder", "link", "link latest"]),
        output=st.sampled_from(SEEN),
        quiet=st.booleans(),
        roots=st.sampled_from([None, None, None, "alt", "linked", "models in a run"]),
    )
    def resume_in_place(self, pick, how, output, quiet, roots):
        """A run at home by its folder, latest, state file, absolute path or a symlink to its folder: in place
        (a fork where roots are given)."""
        run = self.homes()[pick % len(self.homes())]
        self.begin("resume_in_place", run=run, how=how, output=output, quiet=quiet, roots=roots)
        link = Path("links") / f"link{next(self.names)}"
        if how.startswith("link"):
            (self.dir / link.parent).mkdir(exist_ok=True)
            (self.dir / link).symlink_to(self.dir / run.models)
        target = {
            "folder": run.models,
            "latest": run.models / run.latest,
            "absolute folder": self.dir / run.models,
            "state": run.models / state_name(run.latest),
            "link": link,
            "link latest": link / run.latest,
        }[how]
        by_folder = how in ("folder", "absolute folder", "link")
        self.resume(run, target, run.latest, by_folder, output, quiet, given=self.given_roots(roots))
        self.end()

    @precondition(
        lambda self: [r for r in self.homes() if (self.dir / r.models).is_dir()] and self.room("resume_inside")
    )
    @rule(
        pick=st.integers(0, 10**6),
        what=st.sampled_from(["dot", "latest", "state", "older", "up"]),
        output=st.sampled_from(SEEN),
    )
    def resume_inside(self, pick, what, output):
        """cd into a run's folder and resume by a relative path: in place where it is the latest, else a fork
        beside the source (never inside it)."""
        runs = [r for r in self.homes() if (self.dir / r.models).is_dir()]
        run = runs[pick % len(runs)]
        older = sorted(p.name for p in (self.dir / run.models).glob("*.keras") if p.name != run.latest)
        what = "latest" if what == "older" and not older else what
        checkpoint = older[pick % len(older)] if what == "older" else run.latest
        self.begin("resume_inside", run=run, what=what, checkpoint=checkpoint, output=output)
        target = {
            "dot": Path("."),
            "up": Path("..") / run.models.name,
            "state": Path(state_name(checkpoint)),
        }.get(what, Path(checkpoint))
        self.resume(run, target, checkpoint, what in ("dot", "up"), output, quiet=True, cwd=run.models)
        self.end()

    @precondition(lambda self: self.runs and self.room("resume_older"))
    @rule(
        pick=st.integers(0, 10**6),
        which=st.integers(0, 10**6),
        as_state=st.booleans(),
        roots=st.sampled_from([None, None, "alt", "linked", "plots in a run"]),
        tensorboard=st.booleans(),
    )
    def resume_older(self, pick, which, as_state, roots, tensorboard):
        """From an older checkpoint or best.keras: a new run (refused, where the machine damaged that file)."""
        run = self.runs[pick % len(self.runs)]
        folder = self.dir / run.models
        older = sorted(p.name for p in folder.glob("*.keras") if p.name != run.latest)
        self.begin("resume_older", run=run, choices=older, roots=roots, tb=tensorboard)
        if older:
            checkpoint = older[which % len(older)]
            target = run.models / (state_name(checkpoint) if as_state else checkpoint)
            given = self.given_roots(roots)
            self.resume(run, target, checkpoint, False, given=given, tensorboard=tensorboard)
        self.end()

    @precondition(lambda self: self.away() and self.room("resume_away"))
    @rule(pick=st.integers(0, 10**6), how=st.sampled_from(["folder", "latest"]), absolute=st.booleans())
    def resume_away(self, pick, how, absolute):
        """A copied or moved run's folder, or its latest: a new run beside it, and the source stays as it is."""
        run = self.away()[pick % len(self.away())]
        self.begin("resume_away", run=run, how=how, absolute=absolute)
        if run.latest is None:
            self.end()
            return
        target = run.models if how == "folder" else run.models / run.latest
        self.resume(run, self.dir / target if absolute else target, run.latest, by_folder=how == "folder")
        self.end()

    # ---- Rules: signals ------------------------------------------------------------------------------------------
    @precondition(lambda self: self.room("interrupt"))
    @rule(
        kind=st.sampled_from(["new", "resume"]),
        pick=st.integers(0, 10**6),
        sig=st.sampled_from(SIGNALS),
        delay=st.floats(0.0, 20.0),
        to=st.sampled_from(["process", "group"]),
        more=st.sampled_from(["one", "one", "two", "burst"]),
        gap=st.floats(0.0, 1.0),
        output=st.sampled_from(OUTPUTS),
        quiet=st.booleans(),
        when=st.sampled_from(["from the start", "after a save"]),
    )
    def interrupt(self, kind, pick, sig, delay, to, more, gap, output, quiet, when):
        """A training command stopped by a signal (or two, or a burst every 2 ms), to the script or to its whole
        process group (`| head`, `| tee` die of it too), after `delay` seconds: 128 + the first signal, everything
        saved and the line that continues it; before training, 128 + the signal and nothing made; in Python's first
        moments, before the handler is set, killed with nothing of a run left behind. `delay` counts from the start, or
        from the command's first save (run.json naming a new latest: training is under way)."""
        runs = self.pristine()
        run = runs[pick % len(runs)] if kind == "resume" and runs else None
        self.begin(
            "interrupt",
            starts=kind if run else "new",
            run=run,
            signal=sig.name,
            delay=round(delay, 2),
            to=to,
            more=more,
            gap=round(gap, 3),
            output=output,
            quiet=quiet,
            when=when,
        )
        quiet_flag = ["--quiet"] if quiet else []
        if run is None:
            expected, saved, before_csv = self.next_name("CartPole-v1"), None, None
            argv = ["train", *[a for a in LONG if a != "--quiet"], *quiet_flag]
            roots = [Path("models") / expected, Path("plots") / expected]
        else:
            expected, saved = None, self.checkpoint_rows(run.models / run.latest)
            before_csv = csv_rows(self.dir / run.plots / "training_log.csv")
            budget = self.budget(run.models / run.latest) + 2400
            argv = ["train", "--resume", str(run.models), "--total-steps", str(budget), "--checkpoint-every", "5"]
            argv += quiet_flag
            roots = [run.models, run.plots]
        before = self.snapshot()
        cmd = self.start(argv, output, head=pick % 400)
        if when == "after a save":
            self.first_save(cmd, roots[0], run and run.latest)
            delay %= 3
        if output == "tee killed":  # tee gone half way to the signal: the bar's next write meets a closed pipe
            threading.Timer(delay / 2, lambda: cmd.others[0].poll() is None and cmd.others[0].kill()).start()
        time.sleep(delay)
        sent = [sig] if self.send(cmd, sig, to) else []
        if more == "two":
            time.sleep(gap)
            sent += [SIGNALS[pick % 3]] if self.send(cmd, SIGNALS[pick % 3], to) else []
        elif more == "burst":
            for i in range(int(gap * 500)):
                sent += [SIGNALS[(pick + i) % 3]] if self.send(cmd, SIGNALS[(pick + i) % 3], to) else []
                time.sleep(0.002)
        done = self.collect(cmd)
        after = self.snapshot()
        self.only_changed(before, after, roots, done)
        self.stopped_as_it_must(done, run, roots, sent, delay, quiet, saved, before_csv, before)
        self.end()

    def first_save(self, cmd: Command, models: Path, latest: str | None):
        """Until run.json in `models` names another latest than `latest` (or the command ends)."""
        while cmd.process.poll() is None and time.monotonic() - cmd.started < TIMEOUT / 2:
            try:
                if dqn.read_run_file(self.dir / models).get("latest") not in (None, latest):
                    return
            except (ValueError, OSError):  # being replaced, or not made yet
                pass
            time.sleep(0.02)

    def send(self, cmd: Command, sig, to) -> bool:
        try:
            os.killpg(cmd.pgid, sig) if to == "group" else cmd.process.send_signal(sig)
            return cmd.process.poll() is None
        except ProcessLookupError:
            return False

    def stopped_as_it_must(self, done, run, roots, sent, delay, quiet, saved, before_csv, before):
        """Two signals that land together (or while a compiled call holds them) are taken lowest number first, as
        the kernel hands them over: the exit is 128 + the one taken first, which the stop line names."""
        after = self.snapshot()
        wrote = any(p for p in self.changed(before, after) if p.name != ".lock")
        if done.rc < 0 and "late-signal" in KNOWN and wrote and len(sent) > 1 and delay >= EARLY:
            # Known (issue 43's item 11, as the script stands): a later signal that lands as the interpreter exits,
            # the last lines printed and every file saved, kills it with the signal's default (-15, not 129).
            stop = next((line for line in done.out if line.startswith("stopped by ")), None)
            self.say(kind="observation", what="known defect: killed by a later signal as it exited", rc=done.rc)
            done.rc = 128 + signal.Signals[stop.split()[2].rstrip(":")] if stop else 128 + sent[0]
        sig = next((s for s in sent if done.rc in (128 + s, -s)), sent[0] if sent else None)
        if sig is not None and delay < EARLY and (done.rc < 0 or done.rc == 128 + sig and not wrote):
            # In Python's first moments, before the script's handler is set: the signal's default (SIGINT: exit 130
            # in silence, or -2), or noted while the file loads: 128 + the signal, nothing made.
            assert done.rc in {-sig, 128 + sig}, (done.rc, done.stderr[-2000:])
            assert "Traceback" not in done.stderr, done.stderr[-3000:]
            assert not wrote, f"{done.argv}: killed at the start, yet it wrote files"
            self.say(kind="observation", what="signal before training", rc=done.rc)
            return
        self.ended(done, {0} | ({128 + sig} if sig else set()))
        if done.rc and not wrote:  # noted while TensorFlow loaded: nothing made, nothing changed
            assert not done.seen_out or not any(line.startswith("stopped by") for line in done.out), done.out
            self.say(kind="observation", what="signal while TensorFlow loaded", rc=done.rc)
            return
        if done.rc and done.seen_out:
            assert done.out[-2].startswith(f"stopped by {sig.name}: saved "), done.out
            self.continues(done, roots[0], quiet, Path("."))
        elif done.rc == 0 and done.seen_out:
            assert done.out[-2].startswith(f"done: {roots[0].name}, "), done.out
        if run is None:
            new = self.add_run(*roots)
            self.whole(new.models, new.plots)
        else:
            assert not done.seen_out or done.out[0].startswith("resuming "), done.out
            self.kept_its_checkpoints(before, after, run)
            budget = dqn.read_state(self.dir / run.models / run.latest)[1]["env_steps"] + MORE + 2400
            self.went_on_in_place(run, run.latest, done, before_csv, saved, budget)

    # ---- Rules: what a user does to the files ----------------------------------------------------------------------
    @precondition(lambda self: self.runs and self.room("copy_run"))
    @rule(pick=st.integers(0, 10**6), where=st.sampled_from(["elsewhere", "models"]), plots_too=st.booleans())
    def copy_run(self, pick, where, plots_too):
        """cp -r of a run's models folder (and its plots folder): a copy resumes as a new run."""
        run = self.runs[pick % len(self.runs)]
        models, plots = self.copy_names(run, where)
        self.begin("copy_run", run=run, to=models, plots_too=plots_too)
        shutil.copytree(self.dir / run.models, self.dir / models, symlinks=True)
        if plots_too and run.plots and (self.dir / run.plots).is_dir():
            shutil.copytree(self.dir / run.plots, self.dir / plots, symlinks=True)
        self.runs.append(Run(models.name, models, None, False, run.latest, dict(run.damaged), copy=True))
        self.end()

    def copy_names(self, run: Run, where: str) -> tuple[Path, Path]:
        k = next(self.names)
        if where == "elsewhere":
            return Path("elsewhere") / f"copy{k}" / run.models.name, Path("elsewhere") / f"copy{k}" / "plots"
        name = f"{run.models.name}-copy{k}"
        return run.models.parent / name, (run.plots or run.models.parent.parent / "plots").parent / name

    @precondition(lambda self: self.pristine() and self.room("copy_while_training"))
    @rule(pick=st.integers(0, 10**6), delay=st.floats(0.0, 15.0), where=st.sampled_from(["elsewhere", "models"]))
    def copy_while_training(self, pick, delay, where):
        """cp -r of a run's folders while a resume trains it: the resume goes on as if nothing happened; the copy
        may hold any mix of two saves (and so resumes as a new run, or is refused)."""
        run = self.pristine()[pick % len(self.pristine())]
        models, plots = self.copy_names(run, where)
        self.begin("copy_while_training", run=run, to=models, delay=round(delay, 2))
        budget, saved = self.budget(run.models / run.latest) + 1600, self.checkpoint_rows(run.models / run.latest)
        before_csv = csv_rows(self.dir / run.plots / "training_log.csv")
        argv = ["train", "--resume", str(run.models), "--total-steps", str(budget), "--checkpoint-every", "3"]
        before = self.snapshot()
        cmd = self.start([*argv, "--quiet"])
        time.sleep(delay)
        for source, to in ((run.models, models), (run.plots, plots)):
            try:
                shutil.copytree(self.dir / source, self.dir / to, symlinks=True, dirs_exist_ok=True)
            except shutil.Error as error:  # a file renamed or replaced while cp read the folder: cp says so, goes on
                self.say(kind="observation", what="copy met a moving file", errors=str(error)[:300])
        done = self.collect(cmd)
        after = self.snapshot()
        self.ended(done, {0})
        self.only_changed(before, after, [run.models, run.plots, models, plots], done)
        self.kept_its_checkpoints(before, after, run)
        self.went_on_in_place(run, run.latest, done, before_csv, saved, budget)
        latest = (self.info(Run("", models, None, False)) or {}).get("latest")
        self.runs.append(Run(models.name, models, None, False, latest, dict(run.damaged), copy=True, torn=True))
        self.end()

    @precondition(lambda self: self.runs and self.room("move_run"))
    @rule(
        pick=st.integers(0, 10**6),
        plots_too=st.booleans(),
        back=st.booleans(),
        to=st.sampled_from(["elsewhere", "elsewhere renamed", "renamed"]),
    )
    def move_run(self, pick, plots_too, back, to):
        """mv of a run's models folder (and its plots folder) elsewhere, to a new name, or back where that is free."""
        if back:
            runs = [r for r in self.runs if r.away_from and not any((self.dir / p).exists() for p in r.away_from if p)]
        else:
            runs = [r for r in self.homes() if not r.copy and (self.dir / r.models).is_dir()]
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
            self.end()
            return
        k = next(self.names)
        if to == "renamed":
            models = run.models.parent / f"{run.models.name}-renamed{k}"
            plots = run.plots.parent / models.name if plots_too else run.plots
        else:
            name = run.models.name + ("-old" if to == "elsewhere renamed" else "")
            models = Path("elsewhere") / f"moved{k}" / name
            plots = Path("elsewhere") / f"moved{k}" / "plots" / name if plots_too else run.plots
        self.begin("move_run", run=run, to=models, plots_to=plots)
        (self.dir / models.parent).mkdir(parents=True, exist_ok=True)
        shutil.move(self.dir / run.models, self.dir / models)
        if plots_too and (self.dir / run.plots).is_dir():
            (self.dir / plots.parent).mkdir(parents=True, exist_ok=True)
            shutil.move(self.dir / run.plots, self.dir / plots)
        else:
            plots = run.plots
        run.away_from, run.models, run.plots, run.home = (run.models, run.plots), models, plots, False
        self.end()

    @precondition(lambda self: self.runs and self.room("damage"))
    @rule(
        pick=st.integers(0, 10**6),
        what_file=st.sampled_from(
            ["latest", "latest state", "older", "older state", "best", "best state", "run.json", "csv", "owner"]
        ),
        how=st.sampled_from(["delete", "truncate", "garbage", "wrong type", "echo"]),
    )
    def damage(self, pick, what_file, how):
        """rm, a copy cut short, random bytes written over one of a run's files; run.json of a wrong type; .owner
        written again with `echo` (a newline after it: no damage)."""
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
        if how in ("wrong type", "echo") and name != {"wrong type": "run.json", "echo": dqn.OWNER}[how]:
            how = "garbage"
        in_plots = name in ("training_log.csv", dqn.OWNER)
        path = (self.dir / run.plots if in_plots and run.plots else folder) / (name or "")
        self.begin("damage", run=run, file=path.relative_to(self.dir) if name else None, how=how)
        if name and path.is_file() and (not in_plots or run.plots):
            data = path.read_bytes()
            if how == "delete":
                path.unlink()
            elif how == "truncate":
                path.write_bytes(data[: len(data) // 2])
            elif how == "garbage":
                path.write_bytes(os.urandom(max(16, len(data) // 4)))
            elif how == "wrong type":
                try:
                    info = json.loads(data)
                except ValueError:
                    info = {}
                path.write_text(json.dumps(WRONG_TYPES[pick % len(WRONG_TYPES)](info)))
            else:  # echo PATH > plots/RUN/.owner
                path.write_text(data.decode(errors="replace").strip() + "\n")
                self.end()
                return
            run.damaged[name] = sha(path) if path.exists() else None
        self.end()

    # ---- Rules: play --gif -------------------------------------------------------------------------------------------
    @precondition(lambda self: self.runs and self.room("play_gif"))
    @rule(
        pick=st.integers(0, 10**6),
        what=st.sampled_from(["best", "latest", "folder"]),
        to=st.sampled_from(["new", "existing gif", "not a gif", "fifo", "device", "folder"]),
        output=st.sampled_from(OUTPUTS),
    )
    def play_gif(self, pick, what, to, output):
        """play --gif outside every run: a new file, or a GIF it replaces; a file that is no GIF, a FIFO, a device
        node or a folder is refused in one line and left as it was."""
        run = self.runs[pick % len(self.runs)]
        source, checkpoint = self.play_source(run, what)
        k = next(self.names)
        gif = {
            "existing gif": self.gifs[pick % len(self.gifs)] if self.gifs else None,
            "not a gif": Path("gifs") / "notes.txt",
            "fifo": Path("gifs") / f"pipe{k}.gif",
            "device": Path("gifs") / f"null{k}.gif",
            "folder": Path("gifs") / f"folder{k}.gif",
        }.get(to) or Path("gifs") / f"agent{k}.gif"
        to = "new" if to == "existing gif" and not self.gifs else to
        if to == "fifo":
            os.mkfifo(self.dir / gif)
        elif to == "device":
            os.mknod(self.dir / gif, stat.S_IFCHR | 0o666, os.makedev(1, 3))  # a /dev/null of its own (as root)
        elif to == "folder":
            (self.dir / gif).mkdir()
        kind = stat.S_IFMT(os.lstat(self.dir / gif).st_mode) if (self.dir / gif).exists() else None
        self.begin("play_gif", run=run, source=source, gif=gif, to=to, output=output)
        plays = (self.dir / checkpoint).is_file() and checkpoint.name not in run.damaged
        before = self.snapshot()
        done = self.command(["play", str(source), *PLAY, "--gif", str(gif)], output, head=pick % 200)
        after = self.snapshot()
        if to not in ("new", "existing gif"):
            self.ended(done, {2})
            if done.seen_err and plays:
                why = "is a file that is not a GIF" if to == "not a gif" else "is not a plain file"
                assert why in done.err[0], done.err
            self.only_changed(before, after, [], done)
            assert stat.S_IFMT(os.lstat(self.dir / gif).st_mode) == kind, f"{gif} is no longer what it was"
        else:
            self.ended(done, {0} if plays else {2})
            self.only_changed(before, after, [gif] if plays else [], done)
            if plays:
                if done.seen_out:
                    assert re.fullmatch(rf"wrote {re.escape(str(gif))}: the first episode, \d+ steps", done.out[-1])
                with Image.open(self.dir / gif) as image:
                    assert image.format == "GIF" and image.n_frames >= 1
                self.gifs.append(gif) if gif not in self.gifs else None
        self.end()

    @precondition(lambda self: self.runs and self.room("play_gif_inside"))
    @rule(
        pick=st.integers(0, 10**6),
        what=st.sampled_from(["best", "latest", "folder"]),
        into=st.sampled_from(["models new", "plots new", "models file", "plots file", "models sub", "plots sub"]),
    )
    def play_gif_inside(self, pick, what, into):
        """play --gif into a run's folder (one its run.json or .owner marks), or a folder inside it: refused, exit 2,
        nothing touched."""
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
        if into.endswith("sub"):
            (self.dir / folder / "sub").mkdir(exist_ok=True)
            gif = folder / "sub" / "agent.gif"
        else:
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
        checkpoint = run.models / ("best.keras" if what == "best" or run.latest is None else run.latest)
        return checkpoint, checkpoint

    # ---- Rules: two commands at once ---------------------------------------------------------------------------------
    @precondition(lambda self: self.pristine() and self.room("two_at_once"))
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
        roots = self.fork_roots(run, Path("."), None)
        new_roots = (run.models.parent, run.plots.parent)
        commands = []
        for i, kind in enumerate(pair):
            if kind == "new":
                argv = ["train", *NEW, "--name", prefix, "--models-dir", str(new_roots[0])]
                argv += ["--plots-dir", str(new_roots[1])]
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
        dones = [self.collect(cmd) for cmd in started]
        after = self.snapshot()
        ways, made = [], []
        for (kind, _), done in zip(commands, dones):
            self.ended(done, {0} if kind in ("new", "older") else {0, 2})
            if kind == "new":
                name = done.out[-2].removeprefix("done: ").split(",")[0]
                assert re.fullmatch(re.escape(prefix) + r"_\d+", name) and new_roots[0] / name not in made, name
                new = self.add_run(new_roots[0] / name, new_roots[1] / name)
                self.whole(new.models, new.plots)
                made += [new.models, new.plots]
                ways.append("new")
                continue
            went = self.how_it_went(done)
            ways.append(went)
            if went == "refused":
                assert "is in use by another command" in done.err[0], done.err
            elif went == "in place":
                made += [run.models, run.plots]
            else:
                new = self.made_a_new_run(done, None, roots, None, Path("."))
                assert new.models not in made, (new, made)
                made += [new.models, new.plots]
        self.say(kind="outcome", outcomes=ways)
        assert ways.count("in place") <= 1, f"two commands resumed {run} in place at once: {ways}"
        if all(kind in ("folder", "latest") for kind in pair):  # one of them had the run, the other waited or forked
            assert ways.count("in place") == 1, ways
        assert ways.count("refused") <= 1 and ("refused" not in ways or "in place" in ways), ways
        self.only_changed(before, after, made, dones)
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
        """Every run at home that the machine left alone: run.json, its latest checkpoint and its CSV agree, and its
        latest loads with its state; in every run at home, best.keras (where the machine left it whole) too."""
        for run in self.pristine():
            record = self.whole(run.models, run.plots, load=False)
            assert dqn.read_run_file(self.dir / run.models)["latest"] == run.latest, run
            assert record["env_steps"] > 0 or record["episodes"] == 0, run
            self.loads(self.dir / run.models / run.latest)
        for run in self.homes():  # best.keras, whatever else the machine damaged in its run
            best = self.dir / run.models / "best.keras"
            if not {"best.keras", "best.state.npz"} & run.damaged.keys() and (self.dir / run.models).is_dir():
                assert best.is_file() == best.with_name("best.state.npz").is_file(), f"{run}: half a best.keras"
                if best.is_file():
                    self.loads(best)

    def teardown(self):
        for mount in self.mounts if self.passed or not KEEP else []:  # a kept folder keeps its small disks
            subprocess.run(["umount", "-l", str(mount)], capture_output=True)
        if self.passed or not KEEP:
            shutil.rmtree(self.dir, ignore_errors=True)
        else:
            print(f"kept the failing sequence's folder: {self.dir} (umount its small disks: {self.mounts})")
        self.say(kind="end", steps=self.step, passed=self.passed)


def test_tour():
    """One fixed sequence that draws each kind of thing the machine draws at least once (a few minutes less than
    chance would need to): run in CI beside the machine's own short sequences."""
    m = CommandSequences()
    steps = [
        lambda: m.first_run(),
        lambda: m.train(None, 1, "pty", False, "linked", True, False),
        lambda: m.play_gif(0, "best", "device", "closed"),
        lambda: m.play_gif(1, "latest", "fifo", "pipes"),
        lambda: m.play_gif(0, "best", "folder", "head"),
        lambda: m.play_gif(1, "best", "new", "no stdout"),  # play >&-
        lambda: m.play_gif_inside(0, "best", "plots sub"),
        lambda: m.train(None, 0, "head", False, None, False, True),
        lambda: m.resume_inside(0, "older", "pty"),
        lambda: m.interrupt("new", 7, signal.SIGINT, 0.2, "group", "two", 0.01, "tee killed", False, "after a save"),
        lambda: m.interrupt("resume", 0, signal.SIGTERM, 0.0, "group", "burst", 0.2, "pty", False, "after a save"),
        lambda: m.move_run(0, True, False, "renamed"),
        lambda: m.resume_away(0, "folder", False),
        lambda: m.damage(1, "run.json", "wrong type"),
        lambda: m.damage(2, "latest state", "garbage"),
        lambda: m.resume_older(1, 0, False, "alt", False),
        lambda: m.copy_while_training(0, 4.0, "elsewhere"),
        lambda: m.full_disk(160, True, "pipes", True, 0),
    ]
    try:
        for step in steps:
            step()
            m.runs_at_home_are_whole()
    finally:
        m.teardown()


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
