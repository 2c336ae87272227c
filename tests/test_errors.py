"""Every mistake gets one clear line that names the flag or the file, exit 2, and nothing written; damaged files and
a disk that fails get one line too, never a traceback."""

import os
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

import keras
import numpy as np
import pytest
from conftest import SCRIPT, SHIPPED, TINY, hashes, headless_env, main_lines, run_cli
from keras import layers

import dqn_cartpole as dqn


@pytest.fixture(scope="module")
def bad_files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("bad")
    (folder / "empty.keras").write_bytes(b"")
    (folder / "random.keras").write_bytes(os.urandom(4096))
    (folder / "notes.keras").write_text("not a model\n")
    inputs = keras.Input((4,))
    keras.Model(inputs, layers.Dense(2)(layers.Lambda(lambda x: x * 2)(inputs))).save(folder / "lambda.keras")
    wide = keras.Input((6,))  # an Acrobot-shaped network: 6 inputs, 3 actions
    keras.Model(wide, layers.Dense(3)(wide)).save(folder / "acrobot.keras")
    (folder / "README.md").write_text("# notes\n")
    (folder / "listed").mkdir()  # a run.json that is JSON, but not an object
    (folder / "listed" / "run.json").write_text("[1, 2]\n")
    (folder / "checkpoints").mkdir()  # a folder of checkpoints with no run.json
    shutil.copyfile(SHIPPED, folder / "checkpoints" / "episode_0010.keras")
    return folder


def refused(argv, cwd, stdout=()) -> str:
    """main(argv) in `cwd`: exit 2, exactly one line `error: ...` on stderr, nothing on stdout (but the lines
    `stdout` allows), nothing written."""
    before = hashes(cwd)
    code, out, err = main_lines(dqn.main, argv)
    assert code == 2 and len(err) == 1 and err[0].startswith("error: "), (code, out, err)
    assert all(any(line.startswith(start) for start in stdout) for line in out), out
    assert hashes(cwd) == before, "it wrote something"
    return err[0]


@pytest.mark.parametrize(
    "argv, expected",
    [
        (["play", "{d}/missing.keras"], "{d}/missing.keras does not exist"),
        (["play", "{d}/empty.keras"], "{d}/empty.keras is not a loadable Keras model file"),
        (["play", "{d}/random.keras"], "{d}/random.keras is not a loadable Keras model file"),
        (["play", "{d}/notes.keras"], "{d}/notes.keras is not a loadable Keras model file"),
        (["play", "{d}/acrobot.keras"], "acrobot.keras maps (6,) to (3,), but CartPole-v1 needs (4,) to (2,)"),
        (["play", "{d}/lambda.keras"], "{d}/lambda.keras carries code"),
        (["play", str(SHIPPED), "--gif", "{d}/no/such/folder/x.gif"], "--gif {d}/no/such/folder/x.gif must name"),
        (["play", str(SHIPPED), "--gif", "{d}"], "--gif {d} is not a plain file (a folder"),
        (["play", "{d}"], "{d} is a folder with no best.keras in it"),
        (["play", str(SHIPPED), "--episodes", "0"], "--episodes must be a positive whole number, got 0"),
        (["play", str(SHIPPED), "--seed", "-1"], "--seed must be a whole number of at least 0, got -1"),
        (["play", str(SHIPPED), "--max-steps", "0"], "--max-steps must be a positive whole number"),
        (["play", str(SHIPPED), "--random"], "not both"),
        (["play"], "give either a CHECKPOINT to play or --random"),
        (["train", "--resume", "{d}"], "{d} is not a run's folder with a checkpoint (its run.json names none)"),
        (["train", "--resume", "{d}/checkpoints"], "{d}/checkpoints is not a run's folder"),  # no run.json
        (["train", "--resume", "{d}/missing.keras"], "{d}/missing.keras does not exist"),
        (["train", "--resume", "{d}/checkpoints/episode_0010.keras"], "has no episode_0010.state.npz beside it"),
        (["train", "--seed", "-1"], "--seed must be a whole number of at least 0, got -1"),
        (["train", "--env", "NoSuchEnv-v0"], "unknown environment id 'NoSuchEnv-v0'"),
        (["train", "--env", "Pendulum-v1"], "Pendulum-v1 has observations"),
        (["train", "--env", "FrozenLake-v1"], "this DQN needs a 1-D Box and Discrete actions"),
        (["train", "--episodes", "0"], "--episodes must be a positive whole number, got 0"),
        (["train", "--epsilon-start", "1.5"], "--epsilon-start must be in [0, 1], got 1.5"),
        (["train", "--epsilon-end", "-0.1"], "--epsilon-end must be in [0, 1]"),
        (["train", "--gamma", "1"], "--gamma must be in [0, 1), got 1.0"),
        (["train", "--batch-size", "20000", "--memory-size", "10000"], "--batch-size cannot exceed --memory-size"),
        (["train", "--checkpoint-every", "0"], "--checkpoint-every must be a positive whole number"),
        (
            ["train", "--memory-size", "500", "--learning-starts", "600"],
            "--learning-starts cannot exceed --memory-size",
        ),
        (["train", "--learning-rate", "0"], "--learning-rate must be positive and finite, got 0.0"),
        (["train", "--learning-rate", "-0.001"], "--learning-rate must be positive and finite"),
        (["train", "--learning-rate", "inf"], "--learning-rate must be positive and finite, got inf"),
        (["train", "--solved-learning-rate", "nan"], "--solved-learning-rate must be positive and finite"),
        (["train", "--num-envs", "12"], "--train-every must be a multiple of --num-envs"),
        (["train", "--name", "/abs"], "--name '/abs' must be 1-80 letters"),
        (["train", "--name", ""], "--name '' must be 1-80 letters"),
        (["train", "--name", "a/b"], "--name 'a/b' must be"),
        (["train", "--name", "x" * 300], "--name 'xxxx"),
        (["train", "--name", ".."], "--name '..' must be"),
        (["train", "--models-dir", "a_file/models"], "a_file/models"),
        (["train", "--plots-dir", "a_file/plots"], "a_file/plots"),
        (["train", "--models-dir", "unplugged"], "unplugged is a link to "),  # a disk not mounted
        (["train", "--plots-dir", "unplugged/plots"], "which is not there (a disk not mounted?)"),
        (["train", "--resume", ""], "--resume needs a checkpoint (a .keras file) or a run's folder, got ''"),
        (["train", "--resume", "{d}/README.md"], "{d}/README.md is not a checkpoint: give a .keras file"),
        (["train", "--resume", "{d}/listed"], "{d}/listed/run.json is damaged"),
        (["play", str(SHIPPED), "--gif", ""], "--gif '' must name a file"),
        (["play", str(SHIPPED), "--gif", "{d}/README.md"], "--gif {d}/README.md is a file that is not a GIF"),
        (["play", str(SHIPPED), "--gif", "a_run/agent.gif"], "--gif a_run/agent.gif lies in a run's folder"),
    ],
)
def test_bad_input_gets_one_clear_line_and_nothing_is_written(bad_files, tmp_path, monkeypatch, argv, expected):
    monkeypatch.chdir(tmp_path)  # where train would make models/ and plots/
    (tmp_path / "a_file").write_text("")
    (tmp_path / "unplugged").symlink_to(tmp_path / "usb" / "models")  # a link to a folder that is not there
    (tmp_path / "a_run").mkdir()
    (tmp_path / "a_run" / "run.json").write_text("{}")
    (tmp_path / "a_run" / ".lock").write_text("")  # a run's models folder: its run.json and its lock
    argv = [a.format(d=bad_files) for a in argv]
    argv = [argv[0], *TINY, *argv[1:]] if argv[0] == "train" else argv  # the flags tested come last and win
    assert expected.format(d=bad_files) in refused(argv, tmp_path)


def test_a_bad_checkpoint_from_the_shell_prints_one_line_and_no_tensorflow_log(bad_files):
    result = run_cli("play", str(bad_files / "random.keras"))
    assert result.returncode == 2
    assert result.stdout == ""
    assert result.stderr.strip().splitlines() == [
        f"error: {bad_files / 'random.keras'} is not a loadable Keras model file (.keras)."
    ]


def test_an_interrupted_save_leaves_the_old_file_whole(tmp_path):
    target = tmp_path / "best.keras"
    target.write_bytes(b"the good model")

    def crash_halfway(tmp):
        with open(tmp, "wb") as f:
            f.write(b"half a mod")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        dqn.atomic_write(target, crash_halfway)
    assert target.read_bytes() == b"the good model"
    assert list(tmp_path.iterdir()) == [target]


def test_a_mistyped_flag_value_gets_the_error_and_one_hint_not_the_usage():
    result = run_cli("train", "--preset", "articel")
    assert result.returncode == 2 and result.stdout == ""
    error, hint = result.stderr.strip().splitlines()  # exactly two lines
    assert error.startswith("error: argument --preset: invalid choice: 'articel'") and "article" in error
    assert hint == "see: python dqn_cartpole.py train --help"


@pytest.mark.parametrize("display", [None, ":97"])  # none at all, or one no X server answers (an ssh -X gone)
def test_play_human_without_a_display_is_refused_in_one_line(monkeypatch, tmp_path, display):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    if display:
        monkeypatch.setenv("DISPLAY", display)
    shown = f"DISPLAY={display}" if display else "DISPLAY is not set"
    assert refused(["play", str(SHIPPED), "--human"], tmp_path) == (
        f"error: --human needs a display and none could be opened ({shown}): play headless, or write an animation"
        " with --gif PATH."
    )


# ---- Damaged files and folders --------------------------------------------------------------------------------
SMALL = ["--total-steps", "800", "--learning-starts", "256", "--checkpoint-every", "10", "--eval-every", "400",
         "--eval-episodes", "2", "--quiet"]  # fmt: skip


def a_run(folder) -> tuple:
    """A finished run at home in `folder`/models and `folder`/plots: its models and plots folders."""
    code, _, err = main_lines(dqn.main, ["train", *SMALL, "--models-dir", str(folder / "models"), "--plots-dir",
                                         str(folder / "plots")])  # fmt: skip
    assert code == 0, err
    return folder / "models" / "CartPole-v1_1", folder / "plots" / "CartPole-v1_1"


def latest(models):
    return models / dqn.read_run_file(models)["latest"]


def test_a_truncated_latest_state_is_named_in_one_line_and_nothing_is_rewritten(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    models, _ = a_run(tmp_path)
    state = dqn.state_path(latest(models))
    state.write_bytes(state.read_bytes()[:1000])
    err = refused(["train", "--resume", str(models), "--total-steps", "1600", "--quiet"], tmp_path)
    assert str(state) in err and "damaged" in err, err


def test_a_keras_file_that_is_not_a_model_is_refused_in_one_line(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    models, _ = a_run(tmp_path)
    (models / "best.keras").write_text("not a model\n")
    err = refused(["play", str(models)], tmp_path)  # a run's folder plays its best.keras
    assert f"{models / 'best.keras'} is not a loadable Keras model file" in err
    latest(models).write_bytes(b"")  # the latest checkpoint's model, cut short: its own run would go on from it
    err = refused(["train", "--resume", str(models), "--total-steps", "1600", "--quiet"], tmp_path, ["resuming "])
    assert latest(models).name in err, err
    older = sorted(models.glob("episode_*.keras"))[0]  # an older one: a resume from it would be a new run
    older.write_bytes(b"")
    err = refused(["train", "--resume", str(older), "--total-steps", "1600", "--quiet"], tmp_path, ["note: "])
    assert older.name in err, err


def no_traceback(code, out, err):
    assert code != 0 and len(err) == 1 and err[0].startswith("error: "), (code, out, err)
    assert not any("Traceback" in line for line in out + err)


def test_a_plots_folder_replaced_by_a_file_before_a_resume_gets_one_line(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    models, plots = a_run(tmp_path)
    shutil.rmtree(plots)
    plots.write_text("a file where the run's plots folder was\n")
    code, out, err = main_lines(dqn.main, ["train", "--resume", str(models), "--total-steps", "1600", "--quiet"])
    no_traceback(code, out, err)
    assert code == 2 and os.path.relpath(plots) in err[0], err  # refused before it trains


def test_a_plots_folder_replaced_by_a_file_mid_run_gets_one_line(tmp_path):
    """From outside, once the run has saved: its next save fails, in one line, and says how to go on."""
    models, plots = tmp_path / "models" / "CartPole-v1_1", tmp_path / "plots" / "CartPole-v1_1"
    train = subprocess.Popen([sys.executable, str(SCRIPT), "train", *SMALL, "--total-steps", "4000", "--no-early-stop",
                              "--checkpoint-every", "3"], cwd=tmp_path, env=headless_env(), stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)  # fmt: skip
    while not (models / "run.json").is_file() or not dqn.read_run_file(models).get("latest"):
        assert train.poll() is None, train.communicate()
        time.sleep(0.02)
    shutil.rmtree(plots)
    plots.write_text("a file\n")
    out, err = train.communicate(timeout=300)
    err = err.strip().splitlines()
    assert train.returncode == 1 and len(err) == 1 and f"could not write plots/{plots.name}/" in err[0], err
    assert out.strip().splitlines()[-1].endswith("--resume models/CartPole-v1_1"), out


@pytest.fixture
def tmpfs(tmp_path):
    """Mount a small tmpfs (needs root): a disk that can fill, or be made read-only."""
    folder = tmp_path / "disk"
    folder.mkdir()

    def mount(*options):
        result = subprocess.run(["mount", "-t", "tmpfs", "-o", ",".join(options), "tmpfs", str(folder)],
                                capture_output=True, text=True)  # fmt: skip
        if result.returncode:
            pytest.skip(f"cannot mount a tmpfs here ({result.stderr.strip()}): needs root")

    def remount(*options):
        subprocess.run(["mount", "-o", ",".join(["remount", *options]), str(folder)], check=True)

    yield folder, mount, remount
    subprocess.run(["umount", str(folder)], capture_output=True)


def test_a_read_only_run_folder_gets_one_line(tmpfs, monkeypatch):
    disk, mount, remount = tmpfs
    mount("size=64m")
    monkeypatch.chdir(disk)
    models, _ = a_run(disk)
    remount("ro")
    before = hashes(disk)
    code, out, err = main_lines(dqn.main, ["train", "--resume", str(models), "--total-steps", "1600", "--quiet"])
    no_traceback(code, out, err)
    assert str(models.parent) in err[0] and "read-only" in err[0].lower(), err  # the new run it would be
    assert hashes(disk) == before
    elsewhere = disk.parent / "elsewhere"  # a new run, read from the read-only one, written elsewhere
    code, out, err = main_lines(
        dqn.main,
        [
            "train",
            "--resume",
            str(models),
            "--total-steps",
            "1600",
            "--quiet",
            "--models-dir",
            str(elsewhere / "m"),
            "--plots-dir",
            str(elsewhere / "p"),
        ],
    )
    assert code == 0 and "so this resume is a new run" in out[0], (code, out, err)
    assert hashes(disk) == before


def test_a_disk_that_fills_mid_run_stops_with_one_line_and_the_last_good_checkpoint_resumes(tmpfs):
    disk, mount, remount = tmpfs
    mount("size=1500k")  # a TINY run's checkpoints are about 350 kB each: the disk fills after the first few
    result = run_cli("train", *TINY, "--checkpoint-every", "5", cwd=disk)
    assert result.returncode == 1, (result.stdout, result.stderr)
    err = result.stderr.strip().splitlines()
    assert len(err) == 1 and "Traceback" not in result.stderr, result.stderr
    assert err[0].startswith("error: could not write ") and "No space left on device" in err[0], err
    good = err[0].split("the run's last good checkpoint is ")[1]
    assert (disk / good).is_file() and dqn.state_path(disk / good).is_file(), err
    dqn.read_state(disk / good)  # whole: it loads
    dqn.load_q_network(disk / good)
    again = result.stdout.strip().splitlines()[-1]
    assert again.startswith("continue with: ") and shlex.split(again)[-1] == str(Path(good).parent), again
    assert str(SCRIPT) in again
    remount("size=64m")  # room again: the checkpoint resumes, as the line says, in its run's folders
    code, out, err = main_lines(dqn.main, ["train", "--resume", str(disk / good), "--quiet"])
    assert code == 0, err
    assert out[0] == f"resuming CartPole-v1_1 at {os.path.basename(good)}" and "done: CartPole-v1_1" in out[-2], out
    assert len(list((disk / "models").iterdir())) == 1
    np.testing.assert_equal(dqn.read_state(latest(disk / "models" / "CartPole-v1_1"))[1]["env_steps"], 1600)
