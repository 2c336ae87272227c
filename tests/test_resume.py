"""An interrupted run, resumed, is the same run: Ctrl-C from outside, its continue line, identical CSV and weights."""

import csv
import dataclasses
import json
import shlex
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from conftest import SCRIPT, headless_env, run_cli

import dqn_cartpole as dqn

DEFAULT = dqn.Settings(seed=5, total_steps=3000, eval_every=1000, eval_episodes=3, checkpoint_every=10)
ARTICLE = dataclasses.replace(dqn.ARTICLE, seed=5, total_steps=1200, eval_every=400, eval_episodes=3)
FLAGS = {
    "default": ["--seed", "5", "--total-steps", "3000", "--eval-every", "1000", "--eval-episodes", "3"],
    "article": ["--preset", "article", "--seed", "5", "--total-steps", "1200", "--eval-every", "400",
                "--eval-episodes", "3"],
}  # fmt: skip


def rows_without_wall_time(path) -> list[dict]:
    with open(path, newline="") as f:
        return [{k: v for k, v in row.items() if k != "wall_seconds"} for row in csv.DictReader(f)]


def final_weights(models) -> list[np.ndarray]:
    return dqn.load_q_network(models / dqn.read_run_file(models)["latest"]).get_weights()


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    """Each setting's run from the command line without an interruption: its CSV and final weights."""
    results = {}
    for name, flags in FLAGS.items():
        folder = tmp_path_factory.mktemp(name)
        assert run_cli("train", *flags, "--quiet", cwd=folder).returncode == 0
        run = "CartPole-v1_1"
        results[name] = (
            rows_without_wall_time(folder / "plots" / run / "training_log.csv"),
            final_weights(folder / "models" / run),
        )
    return results


@pytest.mark.parametrize("name", ["default", "article"])
@pytest.mark.parametrize("delay", [0.0, 0.4, 1.5])  # after the run's first checkpoint
def test_an_interrupted_and_resumed_run_equals_the_uninterrupted_one(tmp_path, uninterrupted, name, delay):
    """Ctrl-C from outside at a drawn moment, then the continue line, as a user pastes it: the same run."""
    expected_rows, expected_weights = uninterrupted[name]
    models, plots = tmp_path / "models" / "CartPole-v1_1", tmp_path / "plots" / "CartPole-v1_1"
    train = subprocess.Popen([sys.executable, str(SCRIPT), "train", *FLAGS[name], "--quiet"], cwd=tmp_path,
                             env=headless_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    while not (models / "run.json").is_file() or not dqn.read_run_file(models).get("latest"):
        assert train.poll() is None, train.communicate()
        time.sleep(0.02)
    time.sleep(delay)
    train.send_signal(signal.SIGINT)
    out, err = train.communicate(timeout=120)
    if train.returncode == 0:  # it had ended before the signal came: nothing to resume
        pytest.skip("the run ended before the signal")
    assert train.returncode == 130 and "Traceback" not in err, err
    before = set(tmp_path.rglob("*"))
    again = shlex.split(out.strip().splitlines()[-1].removeprefix("continue with: "))
    resumed = subprocess.run(again, cwd=tmp_path, env=headless_env(), capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0 and resumed.stdout.startswith("resuming CartPole-v1_1 at "), resumed.stderr
    assert sorted(p.name for p in (tmp_path / "models").iterdir()) == ["CartPole-v1_1"]
    assert before <= set(tmp_path.rglob("*"))
    assert rows_without_wall_time(plots / "training_log.csv") == expected_rows
    assert all(np.array_equal(a, b) for a, b in zip(final_weights(models), expected_weights, strict=True))


def test_a_periodic_checkpoint_resumes_exactly_too(tmp_path, uninterrupted):
    expected_rows, expected_weights = uninterrupted["default"]
    first = dqn.train_and_save(DEFAULT, tmp_path / "m", tmp_path / "p", progress=False)
    periodic = sorted(first.paths.models_dir.glob("episode_*.keras"))[1]
    for path in (first.paths.log, *first.paths.models_dir.glob("best.*")):
        path.unlink()  # resume must not need anything but the checkpoint
    resumed = dqn.train_and_save(DEFAULT, resume=periodic, progress=False)  # an older checkpoint: a new run
    assert resumed.paths.name == "CartPole-v1_2" and resumed.paths.models_dir.resolve().parent == tmp_path / "m"
    assert rows_without_wall_time(resumed.paths.log) == expected_rows
    assert all(
        np.array_equal(a, b) for a, b in zip(final_weights(resumed.paths.models_dir), expected_weights, strict=True)
    )


def test_the_state_file_holds_the_memory_in_order_and_no_pickle(tmp_path):
    config = dataclasses.replace(DEFAULT, total_steps=1600)
    log = dqn.train_and_save(config, tmp_path / "m", tmp_path / "p", progress=False)
    with np.load(dqn.state_path(log.last_checkpoint), allow_pickle=False) as state:  # arrays and JSON only
        rewards, terminated = state["memory_reward"], state["memory_terminated"]
        assert len(rewards) == 1600 and terminated.dtype == bool
        assert all(state[name].dtype != object for name in state.files)


@pytest.mark.parametrize(
    "change, expected",
    [
        (["--hidden-units", "32"], "--hidden-units gives (32,), but episode_"),
        (["--hidden-units", "32"], "network was made for (128, 128): drop the flag"),
        (["--env", "Acrobot-v1"], "--env-id gives Acrobot-v1, but episode_"),
        ("edit", "is damaged"),
        ("older", "was saved by another version of this script (checkpoint format 1, this one reads 2)"),
        (["--num-envs", "48", "--train-every", "48"], "--num-envs 48 does not fit episode_"),
        (["--total-steps", "400", "--no-early-stop"], "at or past the budget; raise --episodes or --total-steps"),
        (["--episodes", "2", "--no-early-stop"], "is at episode "),
        (["--preset", "article"], "--preset does not go with --resume"),
    ],
)
def test_a_state_that_does_not_fit_is_refused_in_one_line_and_nothing_is_lost(tmp_path, capsys, change, expected):
    config = dataclasses.replace(DEFAULT, total_steps=800, learning_starts=256)
    log = dqn.train_and_save(config, tmp_path / "m", tmp_path / "p", progress=False)
    argv, state = ["train", "--resume", str(log.last_checkpoint), "--quiet"], dqn.state_path(log.last_checkpoint)
    expected = f"{state} {expected}" if change == "edit" else expected  # a damaged state: named
    if change == "edit":
        state.write_bytes(state.read_bytes()[:1000])
    elif change == "older":  # the record as versions before the format's number wrote it
        with np.load(state, allow_pickle=False) as arrays:
            contents = {name: arrays[name] for name in arrays.files}
        record = json.loads(str(contents["record"]))
        del record["format"]
        contents["record"] = np.array(json.dumps(record))
        with open(state, "wb") as file:
            np.savez(file, **contents)
    else:
        argv += change
    before = {path: path.is_file() and path.read_bytes() for path in tmp_path.rglob("*")}  # folders too
    capsys.readouterr()
    assert dqn.main(argv) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and err.startswith("error: ") and expected in err, err
    assert {path: path.is_file() and path.read_bytes() for path in tmp_path.rglob("*")} == before


def test_a_run_resumed_with_another_number_of_envs_restarts_its_episodes_and_keeps_learning(tmp_path, capsys):
    config = dataclasses.replace(DEFAULT, total_steps=1600, learning_starts=256)
    log = dqn.train_and_save(config, tmp_path / "m", tmp_path / "p", progress=False)
    iterations = int(np.load(dqn.state_path(log.last_checkpoint))["optimizer_0"])
    capsys.readouterr()
    fewer = dataclasses.replace(config, num_envs=4, total_steps=2400)  # train_every 8 is two steps of 4 envs
    resumed = dqn.train_and_save(fewer, resume=log.last_checkpoint, progress=False)
    assert "they restart" in capsys.readouterr().out
    later = int(np.load(dqn.state_path(resumed.last_checkpoint))["optimizer_0"])
    assert later - iterations == (2400 - 1600) // 8 * 4  # a call of 4 gradient steps every 8 env steps, as before
