"""The command line as a user meets it: train and play as subprocesses, headless; signals; a Windows-like Python."""

import csv
import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import ROOT, SCRIPT, SHIPPED, TINY, hashes, headless_env, main_lines, run_cli
from PIL import Image

import dqn_cartpole as dqn


def read_log(plots_dir):
    with open(plots_dir / "training_log.csv", newline="") as f:
        return list(csv.DictReader(f))


def test_train_writes_checkpoints_best_plot_and_log_and_each_command_is_a_run_of_its_own(tmp_path):
    models, plots = tmp_path / "models" / "CartPole-v1_1", tmp_path / "plots" / "CartPole-v1_1"
    result = run_cli("train", *TINY, cwd=tmp_path)  # the defaults: models/ and plots/ where it runs
    assert result.returncode == 0, result.stderr
    assert sorted(models.glob("episode_*.keras"))  # every 10 episodes, and the last
    assert all(dqn.state_path(p).is_file() for p in models.glob("*.keras"))  # best.keras too
    assert (models / "best.keras").is_file()
    assert (plots / "rewards.png").stat().st_size > 10_000
    rows = read_log(plots)
    assert {"episode", "env_steps", "return", "epsilon", "loss", "mean_q", "eval_return", "wall_seconds"} <= set(
        rows[0]
    )
    episodes = [int(r["episode"]) for r in rows if r["episode"]]  # not the final evaluation's row, if any
    assert episodes == list(range(1, len(episodes) + 1)) and len(rows) - len(episodes) <= 1
    assert any(r["eval_return"] for r in rows) and any(not r["eval_return"] for r in rows)
    assert not [p for p in tmp_path.rglob(".*") if p.name not in (".lock", dqn.OWNER)]  # no temporary file left behind
    # Nothing but our own lines: no TensorFlow start-up log, no traceback.
    assert "I0000" not in result.stderr and "absl" not in result.stderr and "Traceback" not in result.stderr
    assert "done: CartPole-v1_1" in result.stdout
    info = json.loads((models / "run.json").read_text())
    assert info["folder"] == str(models.resolve()) and info["plots"] == str(plots.resolve())
    assert info["prefix"] == "CartPole-v1" and (models / info["latest"]).is_file()
    # A second command, the same or another, is a run of its own, and the first run's files stay.
    before = hashes(tmp_path)
    again = run_cli("train", *TINY, "--seed", "1", cwd=tmp_path)
    assert again.returncode == 0, again.stderr
    assert "done: CartPole-v1_2" in again.stdout and (tmp_path / "models" / "CartPole-v1_2" / "best.keras").is_file()
    assert hashes(tmp_path).items() >= before.items()  # every file and folder of the first run, byte for byte
    assert read_log(tmp_path / "plots" / "CartPole-v1_2") != read_log(plots)
    # A mistake in any flag is refused before anything is made or written.
    before = hashes(tmp_path)
    for bad in (["--seed", "-1"], ["--tensorboard", "a_file"], ["--gamma", "2"]):
        refused = run_cli("train", *TINY, *bad, cwd=tmp_path)
        assert refused.returncode == 2 and refused.stderr.startswith("error: "), refused.stderr
        assert hashes(tmp_path) == before
    assert "--seed" in run_cli("train", "--seed", "-1", cwd=tmp_path).stderr


def test_the_same_seed_gives_the_same_log_run_to_run(tmp_path):
    logs = []
    for name in ("a", "b"):
        argv = ["train", *TINY, "--seed", "3", "--name", name, "--models-dir", str(tmp_path / "m"), "--plots-dir",
                str(tmp_path / "p")]  # fmt: skip
        code, _, err = main_lines(dqn.main, argv)
        assert code == 0, err
        rows = read_log(tmp_path / "p" / f"{name}_1")
        logs.append([{k: v for k, v in row.items() if k != "wall_seconds"} for row in rows])
    assert logs[0] == logs[1]
    assert any(row["loss"] for row in logs[0])  # the runs did train


def test_help_and_a_mistyped_flag_answer_at_once():
    for argv, lines in ((["--help"], None), (["train", "--help"], None), (["train", "--bogus"], 2)):
        start = time.perf_counter()
        result = run_cli(*argv)
        seconds = time.perf_counter() - start
        print(f"python dqn_cartpole.py {' '.join(argv)}: {seconds:.2f} s")
        assert seconds < 2.0, f"{argv}: {seconds:.2f} s"  # TensorFlow is not loaded to print help or an error
        if lines is None:
            assert result.returncode == 0 and "usage:" in result.stdout
        else:
            assert result.returncode == 2 and result.stdout == ""
            error, hint = result.stderr.strip().splitlines()  # exactly two lines
            assert error == "error: unrecognized arguments: --bogus"
            assert hint.startswith("see: python dqn_cartpole.py") and hint.endswith("--help"), hint


# ---- play ------------------------------------------------------------------------------------------------------
def mean_return(lines: list[str]) -> float:
    match = re.fullmatch(r"mean return (\S+) over (\d+) episodes \(seed \d+\)", lines[-1])
    assert match, lines[-1]
    return float(match.group(1))


def test_play_the_shipped_checkpoint_headless_solves_cartpole():
    result = run_cli("play", str(SHIPPED.relative_to(ROOT)), "--episodes", "20")  # as the README shows it
    assert result.returncode == 0, result.stderr
    lines = result.stdout.strip().splitlines()
    assert len(lines) == 21 and lines[0].startswith("episode 1: return ")
    assert mean_return(lines) == 500.0 and lines[-1].endswith(f"(seed {dqn.PLAY_SEED})")


def test_play_writes_a_gif_of_the_first_episode(tmp_path):
    gif = tmp_path / "agent.gif"
    code, out, err = main_lines(dqn.main, ["play", str(SHIPPED), "--episodes", "1", "--gif", str(gif)])
    assert code == 0, err
    assert out[-1] == f"wrote {gif}: the first episode, 500 steps"
    with Image.open(gif) as image:  # Pillow merges repeated frames, so count time as well as frames
        durations = []
        for frame in range(image.n_frames):
            image.seek(frame)
            durations.append(image.info["duration"])
        assert image.n_frames >= 100
    assert sum(durations) >= 8000  # milliseconds: a 500-step episode played in real time is 10 s


def test_the_random_agent_fails_quickly_and_lifting_the_limit_lets_the_trained_one_go_on():
    code, out, err = main_lines(dqn.main, ["play", "--random", "--episodes", "20"])
    assert code == 0 and mean_return(out) < 50, err
    code, out, err = main_lines(dqn.main, ["play", str(SHIPPED), "--episodes", "3", "--max-steps", "1000"])
    assert code == 0 and len(out) == 4, err
    assert mean_return(out) > 500


@pytest.fixture
def virtual_display():
    """A real X server with no screen (Xvfb), as a desktop would give play --human."""
    if shutil.which("Xvfb") is None or shutil.which("xwininfo") is None:
        pytest.skip("needs Xvfb and xwininfo (Debian's xvfb and x11-utils; .ci/run installs them)")
    display = f":{100 + os.getpid() % 400}"
    # -noreset: an X server whose last client leaves resets, dropping whoever connects meanwhile. Each xwininfo
    # poll below is often that last client, and SDL, dropped, would draw the env's window offscreen in silence.
    server = subprocess.Popen(["Xvfb", display, "-screen", "0", "800x600x24", "-nolisten", "tcp", "-noreset"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    deadline = time.time() + 20
    while subprocess.run(["xwininfo", "-root", "-display", display], capture_output=True).returncode != 0:
        assert server.poll() is None and time.time() < deadline, "Xvfb did not start"
        time.sleep(0.1)
    yield display
    server.terminate()
    server.wait(timeout=10)


def test_play_human_opens_a_window_where_there_is_a_display(virtual_display):
    # No SDL_VIDEODRIVER=dummy either: an earlier GIF in this process sets it for off-screen frames.
    env = {k: v for k, v in headless_env().items() if k != "SDL_VIDEODRIVER"} | {"DISPLAY": virtual_display}
    command = [sys.executable, str(SCRIPT), "play", str(SHIPPED), "--human", "--episodes", "2", "--max-steps", "100"]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    windows = set()
    while process.poll() is None:  # CartPole draws on a 600x400 window: look for it while the episode runs
        tree = subprocess.run(["xwininfo", "-root", "-tree", "-display", virtual_display], capture_output=True,
                              text=True).stdout  # fmt: skip
        windows |= set(re.findall(r"\b(\d+x\d+)\+", tree))
        time.sleep(0.05)
    stdout, stderr = process.communicate()
    assert process.returncode == 0, stderr
    assert "600x400" in windows, windows
    lines = stdout.strip().splitlines()
    assert lines[:2] == ["episode 1: return 100", "episode 2: return 100"] and mean_return(lines) == 100


# ---- Signals: Ctrl-C and SIGTERM save everything, and the printed line resumes -----------------------------------
def start_training(command_prefix, cwd, folder, *extra):
    """A run into folders with a space in their names, stopped by the caller once two checkpoints are saved."""
    models = folder / "my runs" / "m" / "CartPole-v1_1"
    command = [*command_prefix, "train", "--quiet", "--checkpoint-every", "5", "--total-steps", "4000",
               "--no-early-stop", "--learning-starts", "128", "--models-dir", str(folder / "my runs" / "m"),
               "--plots-dir", str(folder / "my runs" / "p"), *extra]  # fmt: skip
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=cwd,
                               env=headless_env())  # fmt: skip
    deadline = time.time() + 120
    while len(list(models.glob("episode_*.keras"))) < 2:  # well inside the training loop
        assert process.poll() is None and time.time() < deadline, process.communicate()
        time.sleep(0.05)
    return process, models, folder / "my runs" / "p" / "CartPole-v1_1"


def check_stopped(process, sig, code, models, plots) -> str:
    """The exit code, whole files, and the printed `continue with:` line."""
    stdout, stderr = process.communicate(timeout=120)
    assert process.returncode == code, stderr
    assert "Traceback" not in stderr
    latest = models / dqn.read_run_file(models)["latest"]
    dqn.load_q_network(latest)  # whole: it loads
    arrays, record = dqn.read_state(latest)
    rows = read_log(plots)
    episodes = [row for row in rows if row["episode"]]
    assert record["episodes"] == int(episodes[-1]["episode"]) and record["env_steps"] >= int(rows[-1]["env_steps"])
    assert (plots / "rewards.png").is_file()
    lines = stdout.strip().splitlines()
    assert lines[-2].startswith(f"stopped by {sig.name}: saved ") and str(latest.name) in lines[-2], lines
    assert lines[-1].startswith("continue with: "), lines
    return lines[-1].removeprefix("continue with: ")


@pytest.mark.parametrize(
    "sig, code, where",
    [(signal.SIGINT, 130, "as the README runs it"), (signal.SIGTERM, 143, "by a path from another folder")],
)
def test_a_signal_saves_everything_and_the_printed_line_resumes_the_run(tmp_path, sig, code, where):
    if where == "as the README runs it":  # python dqn_cartpole.py ... in the repository
        cwd, prefix = ROOT, [sys.executable, "dqn_cartpole.py"]
    else:  # from a folder of one's own, the script by a relative path
        cwd, prefix = tmp_path, [sys.executable, os.path.relpath(SCRIPT, tmp_path)]
    process, models, plots = start_training(prefix, cwd, tmp_path)
    process.send_signal(sig)
    again = check_stopped(process, sig, code, models, plots)
    words = [word for word in shlex.split(again) if word != "--quiet"]  # it carries --quiet on, as given
    assert "--quiet" in again and words[1] == prefix[1] and words[2:4] == ["train", "--resume"], (
        words
    )  # the script as it was typed
    assert (cwd / words[4]).resolve() == models.resolve()  # the run's folder: its run.json names the latest
    stopped_rows = read_log(plots)
    result = subprocess.run(["bash", "-c", again], cwd=cwd, capture_output=True, text=True, timeout=300,
                            env=headless_env())  # fmt: skip
    assert result.returncode == 0, result.stderr
    lines = result.stdout.strip().splitlines()
    assert lines[0].startswith("resuming CartPole-v1_1 at ") and lines[-2].startswith("done: CartPole-v1_1"), lines
    rows = read_log(plots)
    assert rows[: len(stopped_rows)] == stopped_rows and int(rows[-1]["env_steps"]) >= 4000
    assert sorted(p.name for p in models.parent.iterdir()) == ["CartPole-v1_1"]  # the same run went on


def test_a_run_name_may_be_written_in_any_script(tmp_path):
    result = run_cli("train", *TINY, "--name", "名前", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "models" / "名前_1" / "best.keras").is_file() and (tmp_path / "plots" / "名前_1").is_dir()


def test_closing_the_terminal_saves_as_sigterm_does(tmp_path):
    """SIGHUP (a closed terminal, a dropped ssh session): every file whole and the continue line, exit 128 + 1."""
    process, models, plots = start_training([sys.executable, str(SCRIPT)], tmp_path, tmp_path)
    process.send_signal(signal.SIGHUP)
    check_stopped(process, signal.SIGHUP, 129, models, plots)


def test_under_nohup_a_closed_terminal_does_not_stop_the_run(tmp_path):
    """`nohup python dqn_cartpole.py train &`: the hangup nohup was asked to ignore stays ignored."""
    process, models, plots = start_training(["nohup", sys.executable, str(SCRIPT)], tmp_path, tmp_path)
    process.send_signal(signal.SIGHUP)
    stdout, stderr = process.communicate(timeout=300)
    assert process.returncode == 0 and "Traceback" not in stderr, stderr
    assert stdout.strip().splitlines()[-2].startswith("done: CartPole-v1_1, "), stdout


@pytest.mark.parametrize("delay", [0.1, 0.25, 0.5, 1.0, 2.0])
def test_ctrl_c_while_the_script_starts_ends_it_in_silence(tmp_path, delay):
    """While Python, NumPy, Gymnasium and TensorFlow load: exit 130, no traceback, no run left half made."""
    process = subprocess.Popen(
        [sys.executable, str(SCRIPT), "train", *TINY],
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=headless_env(),
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )  # as a terminal has it
    time.sleep(delay)
    process.send_signal(signal.SIGINT)
    stdout, stderr = process.communicate(timeout=300)
    assert process.returncode == 130 and stderr == "", (delay, stderr)
    if (tmp_path / "models").exists():  # it had begun the run: stopped and saved as any Ctrl-C in training
        assert stdout.strip().splitlines()[-1].startswith("continue with: "), stdout


SIGINT_WHILE_DEFINING = """
import dataclasses, os, runpy, signal, sys
real_dataclass = dataclasses.dataclass

def dataclass(cls=None, **kwargs):  # Ctrl-C as the script defines Config, its modules loaded and its handler back
    if getattr(cls, "__name__", "") == "Config":
        os.kill(os.getpid(), signal.SIGINT)
    return real_dataclass(cls, **kwargs)

dataclasses.dataclass = dataclass
sys.argv = sys.argv[1:]
runpy.run_path(sys.argv[0], run_name="__main__")
"""


def test_ctrl_c_while_the_script_defines_its_pieces_ends_it_in_silence(tmp_path):
    """After the modules load and before main runs (a CI run met it at 0.25 s: a traceback from Config's line)."""
    command = [sys.executable, "-c", SIGINT_WHILE_DEFINING, str(SCRIPT), "train", *TINY]
    result = subprocess.run(command, cwd=tmp_path, capture_output=True, text=True, timeout=120, env=headless_env())
    assert (result.returncode, result.stdout, result.stderr) == (130, "", "")
    assert not (tmp_path / "models").exists()


def test_a_python_without_the_requirements_is_told_so_in_one_line(tmp_path):
    """`python dqn_cartpole.py` by a Python that lacks requirements.txt (here: no site-packages, -S)."""
    result = subprocess.run([sys.executable, "-S", str(SCRIPT), "train"], cwd=tmp_path, capture_output=True,
                            text=True, timeout=60, env=headless_env())  # fmt: skip
    assert result.returncode == 1 and result.stdout == "" and len(result.stderr.splitlines()) == 1
    assert result.stderr.startswith("error: No module named ") and "requirements.txt" in result.stderr


def test_a_reader_that_stops_reading_never_stops_training(tmp_path):
    """`train ... | head -1`: the lines after the first go nowhere; training, best.keras and the log all finish."""
    first = subprocess.run([sys.executable, str(SCRIPT), "train", *TINY], cwd=tmp_path, capture_output=True,
                           env=headless_env())  # fmt: skip
    assert first.returncode == 0, first.stderr
    source = sorted((tmp_path / "models" / "CartPole-v1_1").glob("episode_*.keras"))[0]  # not the latest: a fork
    command = f"{shlex.quote(sys.executable)} {shlex.quote(str(SCRIPT))} train {' '.join(TINY)} --total-steps 3200 "
    result = subprocess.run(["bash", "-c", f"set -o pipefail; {command} --resume {source} | head -1"], cwd=tmp_path,
                            capture_output=True, text=True, timeout=300, env=headless_env())  # fmt: skip
    assert result.returncode == 0 and "Traceback" not in result.stderr, result.stderr
    assert result.stdout.startswith("note: ") and len(result.stdout.splitlines()) == 1
    fork, plots = tmp_path / "models" / "CartPole-v1_2", tmp_path / "plots" / "CartPole-v1_2"
    assert dqn.read_state(fork / dqn.read_run_file(fork)["latest"])[1]["env_steps"] == 3200
    assert (fork / "best.keras").is_file() and (plots / "rewards.png").is_file()


UPDATES_UNDER_SIGNALS = """
import signal, time
import numpy as np
import dqn_cartpole as dqn

received, done = [], []
signal.signal(signal.SIGINT, lambda signum, frame: received.append(signum))
signal.signal(signal.SIGTERM, lambda signum, frame: done.append(signum))
agent, rng = dqn.DQN(4, 2, dqn.Config()), np.random.default_rng(0)
states = rng.normal(size=(8, 128, 4)).astype(np.float32)
batch = dqn.Batch(states, rng.integers(2, size=(8, 128)).astype(np.int32), states, np.ones((8, 128), np.float32),
                  np.zeros((8, 128), np.float32))
agent.learn(batch)  # compiled before the signals start
print("ready", flush=True)
deadline = time.time() + 60
while not done and time.time() < deadline:
    agent.learn(batch)
print(len(received), flush=True)
"""


def test_ctrl_c_in_the_middle_of_compiled_updates_never_corrupts_the_process():
    """250 SIGINTs, 5 ms apart, into a loop of compiled updates: before they were held, most runs aborted."""
    process = subprocess.Popen([sys.executable, "-c", UPDATES_UNDER_SIGNALS], cwd=ROOT, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)  # fmt: skip
    assert process.stdout.readline().strip() == "ready"
    sent = 0
    while process.poll() is None and sent < 250:
        process.send_signal(signal.SIGINT)
        sent += 1
        time.sleep(0.005)
    process.send_signal(signal.SIGTERM)  # done: it prints how many SIGINTs its handler saw
    stdout, stderr = process.communicate(timeout=120)
    assert process.returncode == 0, stderr  # was -6, SIGABRT: "corrupted size vs. prev_size while consolidating"
    assert sent == 250 and 0 < int(stdout) <= sent  # held signals that arrive together count once


# ---- Windows, simulated: a Python without signal.pthread_sigmask ---------------------------------------------------
WITHOUT_SIGMASK = """
import runpy, signal, sys
del signal.pthread_sigmask  # as on Windows
codes = []
for argv in {commands} or [sys.argv[1:]]:  # the commands given, else this one
    sys.argv = ["dqn_cartpole.py", *argv]
    try:
        runpy.run_path("dqn_cartpole.py", run_name="__main__")
    except SystemExit as stop:
        codes.append(stop.code)
print("exit codes", codes, flush=True)
sys.exit(max(codes))
"""


def without_sigmask(*commands):
    return [sys.executable, "-c", WITHOUT_SIGMASK.format(commands=[list(c) for c in commands])]


def test_without_signal_masks_train_play_and_ctrl_c_still_work(tmp_path):
    folders = ["--models-dir", str(tmp_path / "m"), "--plots-dir", str(tmp_path / "p")]
    command = without_sigmask(["train", *TINY, *folders], ["play", "models/cartpole_dqn.keras", "--episodes", "3"])
    result = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=300, env=headless_env())
    assert result.returncode == 0, result.stderr
    assert "done: CartPole-v1_1" in result.stdout and "mean return 500.0 over 3 episodes" in result.stdout
    assert result.stdout.strip().splitlines()[-1] == "exit codes [0, 0]" and "Traceback" not in result.stderr

    process, models, plots = start_training(
        without_sigmask(), ROOT, tmp_path / "interrupted"
    )  # `python -c CODE train ...`
    process.send_signal(signal.SIGINT)
    stdout, stderr = process.communicate(timeout=120)
    assert "exit codes [130]" in stdout, (stdout, stderr)
    assert "stopped by SIGINT: saved " in stdout and "continue with: " in stdout and "Traceback" not in stderr
    latest = models / dqn.read_run_file(models)["latest"]
    dqn.read_state(latest), dqn.load_q_network(latest)
    assert Path(plots / "training_log.csv").is_file()
