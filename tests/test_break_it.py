"""Issue 43's review, as a user types it: the thirteen ways a run was lost or mixed at c836ec5, each with a real
pipe, a real closed stream, a real device node or FIFO, a real signal from outside, a real full disk."""

import contextlib
import json
import os
import shutil
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import SCRIPT, TINY, hashes, headless_env, run_cli

LONG = ["--total-steps", "40000", "--no-early-stop", "--learning-starts", "256", "--checkpoint-every", "5",
        "--eval-every", "800", "--eval-episodes", "2"]  # fmt: skip
PY = [sys.executable, str(SCRIPT)]


def latest(models: Path) -> str | None:
    try:
        return json.loads((models / "run.json").read_text())["latest"]
    except (OSError, ValueError, KeyError):
        return None


def wait_for_checkpoint(models: Path, process: subprocess.Popen, timeout: float = 240) -> str:
    """Wait until the run in `models` has saved a checkpoint: its name."""
    end = time.monotonic() + timeout
    while time.monotonic() < end and process.poll() is None:
        if name := latest(models):
            return name
        time.sleep(0.05)
    raise AssertionError(f"no checkpoint in {models} (exit {process.poll()})")


def a_run(cwd: Path, *flags: str) -> Path:
    """A finished run in cwd/models and cwd/plots: its models folder."""
    result = run_cli("train", *TINY, *flags, cwd=cwd)
    assert result.returncode == 0, result.stderr
    return cwd / "models" / "CartPole-v1_1"


def state_steps(models: Path, name: str) -> int:
    import numpy as np

    with np.load(models / name.replace(".keras", ".state.npz")) as state:
        return json.loads(str(state["record"]))["env_steps"]


def log_rows(plots: Path) -> list[str]:
    return (plots / "training_log.csv").read_text().splitlines()[1:]


def one_line_refusal(result: subprocess.CompletedProcess, code: int = 2) -> None:
    assert result.returncode == code, (result.returncode, result.stdout, result.stderr)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    assert "Traceback" not in result.stdout + result.stderr


# 1. Ctrl-C on `train 2>&1 | tee log`: the terminal's SIGINT reaches the whole pipeline, tee dies, the bar is on.
@pytest.mark.parametrize("attempt", [1, 2])
def test_ctrl_c_to_a_pipeline_through_tee_saves_the_stop_and_exits_130(tmp_path, attempt):
    train = subprocess.Popen([*PY, "train", *LONG], cwd=tmp_path, env=headless_env(), stdout=subprocess.PIPE,
                             stderr=subprocess.STDOUT, process_group=0)  # fmt: skip
    tee = subprocess.Popen(["tee", str(tmp_path / "log")], stdin=train.stdout, stdout=subprocess.DEVNULL,
                           process_group=train.pid)  # fmt: skip
    train.stdout.close()  # tee holds the pipe's reading end alone, as in a shell
    models, plots = tmp_path / "models" / "CartPole-v1_1", tmp_path / "plots" / "CartPole-v1_1"
    periodic = wait_for_checkpoint(models, train)
    os.killpg(train.pid, signal.SIGINT)
    assert train.wait(timeout=120) == 130 and tee.wait(timeout=10) != 0
    stop = latest(models)
    assert stop != periodic, "the stop's own save is the latest"
    import numpy as np

    with np.load(models / stop.replace(".keras", ".state.npz")) as state:
        saved_rows = json.loads(str(state["record"]))["log"]["rows"]
    assert len(log_rows(plots)) == len(saved_rows), "the CSV was saved with the stop's checkpoint"
    assert (plots / "rewards.png").is_file()


# 4. `train 2>&1 | head -c 300`: the reader goes after 300 bytes; the run trains on to its end.
def test_a_pipe_whose_reader_leaves_does_not_stop_the_run(tmp_path):
    command = f"{' '.join(PY)} train {' '.join(TINY[:-1])} 2>&1 | head -c 300; echo ${{PIPESTATUS[0]}} > status"
    subprocess.run(["bash", "-c", command], cwd=tmp_path, env=headless_env(), timeout=300, stdout=subprocess.DEVNULL)
    assert (tmp_path / "status").read_text().strip() == "0"
    models, plots = tmp_path / "models" / "CartPole-v1_1", tmp_path / "plots" / "CartPole-v1_1"
    assert state_steps(models, latest(models)) == 1600 and (plots / "rewards.png").is_file()


def test_a_fork_through_a_pipe_whose_reader_leaves_trains_and_saves(tmp_path):
    source = a_run(tmp_path)
    older = sorted(source.glob("episode_*.keras"))[0]
    command = (
        f"{' '.join(PY)} train --resume {older} --total-steps 2400 2>&1 | head -c 100; echo ${{PIPESTATUS[0]}} > s"
    )
    subprocess.run(["bash", "-c", command], cwd=tmp_path, env=headless_env(), timeout=300, stdout=subprocess.DEVNULL)
    assert (tmp_path / "s").read_text().strip() == "0"
    fork = tmp_path / "models" / "CartPole-v1_2"
    assert state_steps(fork, latest(fork)) == 2400


# 5. stdout or stderr closed at start.
@pytest.mark.parametrize("closed", [">&-", "2>&-"])
def test_a_stream_closed_at_start_changes_nothing_but_what_is_printed(tmp_path, closed):
    result = subprocess.run(["bash", "-c", f"{' '.join(PY)} train {' '.join(TINY)} {closed}"], cwd=tmp_path,
                            env=headless_env(), capture_output=True, text=True, timeout=300)  # fmt: skip
    assert result.returncode == 0 and "Traceback" not in result.stdout + result.stderr, result.stderr
    models = tmp_path / "models" / "CartPole-v1_1"
    assert state_steps(models, latest(models)) == 1600
    played = subprocess.run(["bash", "-c", f"{' '.join(PY)} play --random --episodes 2 {closed}"], cwd=tmp_path,
                            env=headless_env(), capture_output=True, text=True, timeout=300)  # fmt: skip
    assert played.returncode == 0 and "Traceback" not in played.stderr, played.stderr


# 2. and 3. What --gif may write: a new file, or a GIF to replace, outside every run's folders.
def test_gif_refuses_a_device_a_fifo_a_text_file_and_a_runs_subfolder(tmp_path):
    models = a_run(tmp_path)
    os.mknod(tmp_path / "null", stat.S_IFCHR | 0o666, os.makedev(1, 3))  # a device node, as /dev/null is
    os.mkfifo(tmp_path / "pipe")
    (tmp_path / "notes.gif").write_text("my notes\n")
    (tmp_path / "plots" / "CartPole-v1_1" / "sub").mkdir()
    before = hashes(tmp_path / "models", tmp_path / "plots")
    kinds = {name: os.lstat(tmp_path / name).st_mode for name in ("null", "pipe", "notes.gif")}
    for target in ("null", "pipe", "notes.gif", "plots/CartPole-v1_1/sub/a.gif", "models/CartPole-v1_1/a.gif"):
        one_line_refusal(run_cli("play", str(models), "--episodes", "1", "--gif", target, cwd=tmp_path))
    assert {name: os.lstat(tmp_path / name).st_mode for name in kinds} == kinds
    assert (tmp_path / "notes.gif").read_text() == "my notes\n"
    assert hashes(tmp_path / "models", tmp_path / "plots") == before
    ok = run_cli("play", str(models), "--episodes", "1", "--gif", "agent.gif", cwd=tmp_path)
    assert ok.returncode == 0 and (tmp_path / "agent.gif").read_bytes()[:6] == b"GIF89a", ok.stderr
    again = run_cli("play", str(models), "--episodes", "1", "--gif", "agent.gif", cwd=tmp_path)  # a GIF: replaced
    assert again.returncode == 0, again.stderr


# 6. A fork whose first save fails on a full disk: its continue line is the command typed, nothing empty stays.
@pytest.fixture
def small_disk(tmp_path):
    disk = tmp_path / "disk"
    disk.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=192k", "tmpfs", str(disk)], capture_output=True)
    if mounted.returncode:
        pytest.skip("cannot mount a tmpfs here: needs root")
    yield disk
    subprocess.run(["umount", str(disk)], capture_output=True)


def test_a_fork_that_saves_nothing_on_a_full_disk_says_the_command_typed_and_leaves_nothing(tmp_path, small_disk):
    source = a_run(tmp_path)
    older = str(sorted(source.glob("episode_*.keras"))[0])
    typed = ["train", "--resume", older, "--models-dir", str(small_disk), "--plots-dir", str(tmp_path / "p2"),
             "--total-steps", "2400", "--tensorboard", "--quiet"]  # fmt: skip
    result = run_cli(*typed, cwd=tmp_path)
    assert result.returncode == 1 and "could not write" in result.stderr, result.stderr
    again = result.stdout.strip().splitlines()[-1]
    assert again.startswith("continue with: ") and again.split()[4:] == typed, again
    assert not list(small_disk.iterdir()) and not list((tmp_path / "p2").iterdir())


# 7. A resume typed from inside a run's folder, or through a link to it: the fork goes beside its source.
def test_a_fork_typed_from_inside_its_source_or_through_a_link_goes_beside_it(tmp_path):
    source = a_run(tmp_path)
    older = sorted(source.glob("episode_*.keras"))[0].name
    inside = run_cli("train", "--resume", older, "--total-steps", "1700", "--quiet", cwd=source)
    assert inside.returncode == 0, inside.stderr
    assert (tmp_path / "models" / "CartPole-v1_2" / "run.json").is_file() and not list(source.glob("*/"))
    assert "not where CartPole-v1_1 left off" in inside.stdout, inside.stdout
    (tmp_path / "link").symlink_to(source)
    linked = run_cli("train", "--resume", f"link/{older}", "--total-steps", "1700", "--quiet", cwd=tmp_path)
    assert linked.returncode == 0, linked.stderr
    assert (tmp_path / "models" / "CartPole-v1_3" / "run.json").is_file()
    assert not (tmp_path / "CartPole-v1_3").exists() and not (tmp_path / "CartPole-v1_1").exists()


# 8. A fork of a moved run takes a name no folder and no .owner names; the original, moved back, is untouched by it.
def test_a_fork_of_a_moved_run_never_takes_a_name_in_use(tmp_path):
    source = a_run(tmp_path)
    for folder, away in ((source, "archive"), (tmp_path / "plots" / "CartPole-v1_1", "archived-plots")):
        (tmp_path / away).mkdir()
        shutil.move(folder, tmp_path / away)  # both of the run's folders moved away
    fork = run_cli("train", "--resume", "archive/CartPole-v1_1", "--total-steps", "2400", "--quiet", cwd=tmp_path)
    assert fork.returncode == 0, fork.stderr
    made = [
        p for root in ("models", "plots", "archive") if (tmp_path / root).is_dir() for p in (tmp_path / root).iterdir()
    ]
    assert {p.name for p in made} == {"CartPole-v1_1", "CartPole-v1_2"} and len(made) == 3, made
    theirs = hashes(*(p for p in made if p.name == "CartPole-v1_2"))
    shutil.move(tmp_path / "archive" / "CartPole-v1_1", tmp_path / "models")  # and back again
    shutil.move(tmp_path / "archived-plots" / "CartPole-v1_1", tmp_path / "plots")
    back = run_cli("train", "--resume", "models/CartPole-v1_1", "--total-steps", "2400", "--quiet", cwd=tmp_path)
    assert back.returncode == 0 and back.stdout.startswith("resuming CartPole-v1_1"), back.stdout + back.stderr
    assert hashes(*(p for p in made if p.name == "CartPole-v1_2")) == theirs


# 9. Roots inside another run's folders are refused before anything is made.
def test_roots_inside_a_runs_folders_are_refused(tmp_path):
    a_run(tmp_path)
    before = hashes(tmp_path / "models", tmp_path / "plots")
    for flags in (["--models-dir", "models/CartPole-v1_1"], ["--plots-dir", "plots/CartPole-v1_1/x"]):
        one_line_refusal(run_cli("train", *TINY, *flags, cwd=tmp_path))
    assert hashes(tmp_path / "models", tmp_path / "plots") == before


# 10. The .owner hint followed with echo, which ends the line: the run is its own again.
def test_an_owner_file_written_with_echo_makes_the_plots_folder_the_runs_again(tmp_path):
    models = a_run(tmp_path)
    (tmp_path / "plots" / "CartPole-v1_1" / ".owner").unlink()
    hint = run_cli("train", "--resume", "models/CartPole-v1_1", "--total-steps", "2400", "--quiet", cwd=tmp_path)
    assert "has no .owner file" in hint.stdout, hint.stdout
    shutil.rmtree(tmp_path / "models" / "CartPole-v1_2")
    shutil.rmtree(tmp_path / "plots" / "CartPole-v1_2")
    subprocess.run(f"echo {models.resolve()} > plots/CartPole-v1_1/.owner", shell=True, cwd=tmp_path, check=True)
    again = run_cli("train", "--resume", "models/CartPole-v1_1", "--total-steps", "2400", "--quiet", cwd=tmp_path)
    assert again.returncode == 0 and again.stdout.startswith("resuming CartPole-v1_1"), again.stdout


# 11. A second signal, and more, in the last milliseconds: the same stop, its lines, no trace of Python.
def test_signals_every_two_milliseconds_after_a_stop_change_nothing(tmp_path):
    train = subprocess.Popen([*PY, "train", *LONG, "--quiet"], cwd=tmp_path, env=headless_env(),
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    wait_for_checkpoint(tmp_path / "models" / "CartPole-v1_1", train)
    while train.poll() is None:  # until it has gone
        with contextlib.suppress(ProcessLookupError):
            train.send_signal(signal.SIGINT)
        time.sleep(0.002)
    out, err = train.communicate(timeout=60)
    assert train.returncode == 130 and "Exception ignored" not in err and "Traceback" not in err, err
    lines = out.strip().splitlines()
    assert lines[-2].startswith("stopped by SIGINT: saved ") and lines[-1].startswith("continue with: "), out


# 12. A full disk at the end of a finished run, at its plot: its continue line makes the plot.
def test_a_plot_that_could_not_be_written_is_made_by_the_continue_line(tmp_path):
    plots = tmp_path / "plots" / "CartPole-v1_1"
    train = subprocess.Popen([*PY, "train", *TINY], cwd=tmp_path, env=headless_env(), stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)  # fmt: skip
    while not plots.is_dir() and train.poll() is None:
        time.sleep(0.01)
    (plots / "rewards.png").mkdir()  # in the plot's way: its write fails as on a full disk
    out, err = train.communicate(timeout=300)
    assert train.returncode == 1 and "rewards.png" in err, err
    (plots / "rewards.png").rmdir()
    again = out.strip().splitlines()[-1].removeprefix("continue with: ")
    result = subprocess.run(again, shell=True, cwd=tmp_path, env=headless_env(), capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert (plots / "rewards.png").read_bytes()[:4] == b"\x89PNG"


# 13. A run.json that is not a run's: one line.
def test_a_run_file_with_a_wrong_type_is_refused_in_one_line(tmp_path):
    models = a_run(tmp_path)
    info = json.loads((models / "run.json").read_text())
    (models / "run.json").write_text(json.dumps(info | {"latest": 5}))
    one_line_refusal(run_cli("train", "--resume", "models/CartPole-v1_1", "--quiet", cwd=tmp_path))
    (models / "run.json").write_text("[1, 2]")
    one_line_refusal(run_cli("train", "--resume", "models/CartPole-v1_1", "--quiet", cwd=tmp_path))
