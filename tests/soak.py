"""Soak test, outside the pytest run: SIGINT and SIGTERM at random moments of a training command.

    python tests/soak.py [TRIES] [SEED]      # 100 tries by default, ~10 minutes on one core

Each try starts `dqn_cartpole.py train` with a small budget, frequent evaluations and checkpoints,
and sends it SIGINT or SIGTERM after a random delay: while TensorFlow loads, while the run is set
up, while it trains, evaluates or saves. Every try must exit with 128 + the signal, saying so, with
a loadable checkpoint, the CSV, the plot, no temporary file and nothing on stderr; a signal that
comes before the script installs its handler (while Python imports TensorFlow, or parses the
command line) must leave nothing behind, and one that comes after the run's last save (as the
process exits) must find every file whole. A try whose run ended before its signal must have exited
0 with the same files. Any other exit (134, an abort, say) is a problem, and the soak fails.
"""

import collections
import csv
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import dqn_cartpole as dqn

SCRIPT = Path(dqn.__file__)
RUN = "CartPole-v1_1"  # each try trains into fresh folders: m/RUN and p/RUN
ARGS = ["train", "--quiet", "--total-steps", "2400", "--learning-starts", "256", "--eval-every", "400",
        "--eval-episodes", "10", "--checkpoint-every", "2", "--no-early-stop"]  # fmt: skip


def check_files(folder: Path, stdout: str) -> str | None:
    """What is wrong with the files a stopped or finished run left, or None."""
    with open(folder / "p" / RUN / "training_log.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    last = next((Path(w.rstrip(",")) for w in stdout.split() if w.endswith(".keras,")), None)
    if last is None:  # a finished run: its last checkpoint is that of its last episode
        episodes = sum(row["episode"] != "" for row in rows)
        last = folder / "m" / RUN / f"episode_{episodes:04d}.keras"
    dqn.load_q_network(last)
    record = dqn.read_state(last)[1]
    saved = len(record["log"]["rows"])
    if saved != len(rows):
        return f"{last.name} holds {saved} rows, the CSV {len(rows)}"
    if not (folder / "p" / RUN / "rewards.png").stat().st_size:
        return "empty plot"
    if [
        p for p in folder.rglob(".*") if p.name not in (".lock", ".owner")
    ]:  # the run's lock file and its plots folder's owner, kept
        return f"temporary files left: {[p for p in folder.rglob('.*') if p.name not in ('.lock', '.owner')]}"
    return None


def one_try(folder: Path, seed: int, sig: signal.Signals, delay: float) -> tuple[str, str | None]:
    """(outcome, problem or None) of one try."""
    command = [sys.executable, str(SCRIPT), *ARGS, "--seed", str(seed), "--models-dir", str(folder / "m"),
               "--plots-dir", str(folder / "p")]  # fmt: skip
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(delay)
    process.send_signal(sig)
    stdout, stderr = process.communicate(timeout=300)
    code = process.returncode
    models = folder / "m"
    starting = code == 1 and stderr.strip() == "KeyboardInterrupt"  # Python itself, before running the script
    if (code in (-sig, 128 + sig) or starting) and not any(models.glob("*/*.keras")):
        traceback = " (Python's KeyboardInterrupt traceback)" if "Traceback" in stderr or starting else ""
        return f"exit {code} before the script's handler, nothing written{traceback}", None
    if stderr.strip():
        return f"exit {code}", f"stderr: {stderr.strip()[-2000:]}"
    if code == 0:
        return "finished before the signal", check_files(folder, stdout)
    if code == -sig and "done:" in stdout:  # the handlers are gone: a signal as the process exits kills it
        return f"exit {code} as it exited, after the run finished", check_files(folder, stdout)
    if code != 128 + sig:
        return f"exit {code}", f"expected {128 + sig}; stdout: {stdout[-500:]}"
    if f"stopped by {sig.name}" not in stdout:
        return f"exit {code}", f"no 'stopped by' line: {stdout[-500:]}"
    return f"exit {code}", check_files(folder, stdout)


def main(tries: int = 100, seed: int = 0) -> int:
    # Started in the background (`&`), this process ignores SIGINT, and so would each command it starts: give
    # them Ctrl-C's usual meaning, as in a terminal (a handler, unlike SIG_IGN, is reset in the child).
    signal.signal(signal.SIGINT, signal.default_int_handler)
    rng = random.Random(seed)
    outcomes, problems, started = collections.Counter(), [], time.time()
    for i in range(tries):
        sig = rng.choice([signal.SIGINT, signal.SIGTERM])
        delay = rng.uniform(0.0, 10.0)
        with tempfile.TemporaryDirectory() as tmp:
            try:
                outcome, problem = one_try(Path(tmp), i, sig, delay)
            except Exception as error:  # a file that cannot be read back
                outcome, problem = "unreadable files", f"{type(error).__name__}: {error}"
        outcomes[f"{sig.name}: {outcome}"] += 1
        print(f"try {i + 1:3d}: {sig.name} after {delay:5.2f} s: {outcome}" + (f"  PROBLEM {problem}" * bool(problem)))
        sys.stdout.flush()
        if problem:
            problems.append((i + 1, sig.name, delay, problem))
    print(f"\n{tries} tries in {time.time() - started:.0f} s")
    for outcome, count in sorted(outcomes.items()):
        print(f"  {count:3d}  {outcome}")
    print(f"{len(problems)} problems")
    for number, name, delay, problem in problems:
        print(f"  try {number} ({name} after {delay:.2f} s): {problem}")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main(*(int(a) for a in sys.argv[1:3])))
