"""A run's folders: each command's run of its own, resumes that go on or start a new run, one command per run,
budgets that are exact, signals around the loop, TensorBoard."""

import dataclasses
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import tensorflow as tf
from conftest import SCRIPT, TINY, ScriptedEnv, hashes, headless_env, main_lines, run_cli

import dqn_cartpole as dqn

SMALL = dqn.Settings(seed=1, total_steps=2400, learning_starts=256, eval_every=400, eval_episodes=2, checkpoint_every=5)
SHORT = dataclasses.replace(SMALL, total_steps=800)


@pytest.fixture(scope="module")
def home(tmp_path_factory):
    """A run that ended on its budget, at home in its folders; tests resume it only into new runs."""
    folder = tmp_path_factory.mktemp("home")
    log = dqn.train_and_save(SMALL, folder / "m", folder / "p", progress=False)
    return folder, log


def resume_lines(argv, cwd=None):
    return main_lines(dqn.main, ["train", "--resume", *map(str, argv), "--quiet"])


@pytest.mark.parametrize("which", ["older", "best", "copy", "moved"])
def test_a_resume_from_anything_but_a_runs_latest_at_home_is_a_new_run_that_says_so(home, tmp_path, monkeypatch,
                                                                                     which):  # fmt: skip
    folder, log = home
    monkeypatch.chdir(tmp_path)  # where a new run from a folder away from home goes: models/ and plots/ here
    run = log.paths.models_dir
    if which == "older":
        source = sorted(run.glob("episode_*.keras"))[1]
    elif which == "best":
        source = run / "best.keras"
    elif which == "copy":  # cp -r of the run's folder
        source = tmp_path / "copy" / run.name
        shutil.copytree(run, source)
    else:  # a run of its own, moved: mv models/CartPole-v1_1 elsewhere/
        moved = dqn.train_and_save(SHORT, tmp_path / "mm", tmp_path / "pp", progress=False).paths.models_dir
        source = tmp_path / "elsewhere" / moved.name
        shutil.move(moved, source)
    before = hashes(folder, source)
    at = dqn.read_state(dqn.find_checkpoint(source, to_resume=True))[1]["env_steps"]
    code, out, err = resume_lines([source, "--total-steps", "3200"])
    assert code == 0, err
    assert out[0].startswith("note: ") and ", so this resume is a new run, " in out[0], out
    why = {"older": "is not where CartPole-v1_1 left off", "best": "best.keras is not where CartPole-v1_1 left off",
           "copy": "was copied or moved from", "moved": "was copied or moved from"}[which]  # fmt: skip
    assert why in out[0], out[0]
    assert hashes(folder, source).items() >= before.items()  # every file of the source, byte for byte
    new = re.search(r"this resume is a new run, (\S+) \(", out[0])[1]
    new = (tmp_path / new).resolve()
    assert new != run and new.is_dir() and re.fullmatch(r"CartPole-v1_\d+", new.name), out[0]
    if which in ("older", "best"):
        assert new.parent == run.parent  # beside the run it came from
    assert f"done: {new.name}" in out[-2] and dqn.read_run_file(new)["folder"] == str(new)
    best = dqn.read_state(new / "best.keras")[1]  # best.keras starts afresh: a network of the new run's
    assert best["env_steps"] > at and best["log"]["standing"]["best_episode"] is not None


def test_a_resume_from_a_state_file_goes_on_from_the_checkpoint_beside_it_and_never_overwrites_it(tmp_path):
    log = dqn.train_and_save(SHORT, tmp_path / "m", tmp_path / "p", progress=False)
    latest = log.paths.models_dir / dqn.read_run_file(log.paths.models_dir)["latest"]
    before = hashes(log.paths.models_dir)
    # x.state.npz means x.keras; one more vector step, in which no episode ends: the same episode count
    code, out, err = resume_lines([dqn.state_path(latest), "--total-steps", "808"])
    assert code == 0, err
    assert out[0] == f"resuming CartPole-v1_1 at {latest.name}" and "done: CartPole-v1_1" in out[-2], out
    assert hashes(log.paths.models_dir).items() >= {p: h for p, h in before.items() if p.name != "run.json"}.items()
    now = dqn.read_run_file(log.paths.models_dir)["latest"]
    assert (
        now == latest.name.replace(".keras", "_2.keras") and dqn.read_state(latest.parent / now)[1]["env_steps"] == 808
    )


def test_two_commands_on_one_run_the_second_is_refused_and_writes_nothing(tmp_path):
    run = dqn.train_and_save(SHORT, tmp_path / "m", tmp_path / "p", progress=False).paths
    command = [sys.executable, str(SCRIPT), "train", "--resume", str(run.models_dir), "--total-steps", "1000000",
               "--episodes", "100000", "--quiet"]  # fmt: skip
    first = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=headless_env())
    try:
        line = first.stdout.readline().strip()
        assert line.startswith("resuming CartPole-v1_1 at "), (line, first.stderr.read() if first.poll() else "")
        first.send_signal(signal.SIGSTOP)  # it holds the run; paused, so that nothing changes but what the second does
        before = hashes(tmp_path)
        code, out, err = resume_lines([run.models_dir, "--total-steps", "2000"])
        assert code == 2 and len(err) == 1 and err[0].startswith("error: ") and "in use" in err[0], (code, out, err)
        assert str(run.models_dir) in err[0]
        assert hashes(tmp_path) == before
        first.send_signal(signal.SIGCONT)
        first.send_signal(signal.SIGINT)
        assert first.wait(timeout=120) == 130, first.stderr.read()
    finally:
        first.kill() if first.poll() is None else None


def test_a_second_command_is_refused_while_the_first_trains_and_moves_its_latest_on(tmp_path):
    run = dqn.train_and_save(SHORT, tmp_path / "m", tmp_path / "p", progress=False).paths
    command = [sys.executable, str(SCRIPT), "train", "--resume", str(run.models_dir), "--total-steps", "1000000",
               "--episodes", "100000", "--checkpoint-every", "1", "--quiet"]  # fmt: skip
    first = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=headless_env())
    try:
        assert first.stdout.readline().startswith("resuming CartPole-v1_1 at "), first.stderr.read()
        latest = dqn.read_run_file(run.models_dir)["latest"]
        while dqn.read_run_file(run.models_dir)["latest"] == latest:  # a checkpoint every episode: it moves on
            assert first.poll() is None, first.stderr.read()
        code, out, err = resume_lines([run.models_dir, "--total-steps", "2000000"])
        assert code == 2 and len(err) == 1 and "in use" in err[0], (code, out, err)  # not a new run beside it
        assert sorted(p.name for p in (tmp_path / "m").iterdir()) == ["CartPole-v1_1"]
        first.send_signal(signal.SIGINT)
        assert first.wait(timeout=120) == 130, first.stderr.read()
    finally:
        first.kill() if first.poll() is None else None


def test_a_plots_folder_that_another_run_took_is_never_written_over(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    first = dqn.train_and_save(SHORT, "models", "plots", progress=False, name="col").paths
    shutil.rmtree(first.plots_dir)  # deleted by hand; the next run numbered in these plots takes its name
    second = dqn.train_and_save(SHORT, "m2", "plots", progress=False, name="col").paths
    assert second.plots_dir.resolve() == first.plots_dir.resolve()
    before = hashes(second.plots_dir)
    code, out, err = resume_lines([first.models_dir, "--total-steps", "808"])
    assert code == 0 and f"{first.plots_dir} holds another run's files" in out[0] and "new run" in out[0], (out, err)
    assert hashes(second.plots_dir) == before


def test_one_folder_spelled_two_ways_holds_both_halves_of_the_run(tmp_path, monkeypatch):
    result = run_cli("train", *TINY, "--models-dir", "runs", "--plots-dir", str(tmp_path / "runs"), cwd=tmp_path,
                     timeout=180)  # fmt: skip
    assert result.returncode == 0, result.stderr
    run = tmp_path / "runs" / "CartPole-v1_1"
    assert [p.name for p in (tmp_path / "runs").iterdir()] == ["CartPole-v1_1"]
    assert {"run.json", "best.keras", "training_log.csv", "rewards.png"} <= {p.name for p in run.iterdir()}
    monkeypatch.chdir(tmp_path)
    code, out, err = resume_lines(["runs/CartPole-v1_1", "--total-steps", "1608"])
    assert code == 0 and out[0].startswith("resuming CartPole-v1_1 at "), (out, err)
    # As CleanRL's runs/<run name>/: both roots one folder, run after run.
    tiny = dataclasses.replace(SHORT, total_steps=400)
    first = dqn.train_and_save(tiny, tmp_path / "both", tmp_path / "both", progress=False)
    second = dqn.train_and_save(tiny, tmp_path / "both", tmp_path / "both", progress=False)
    assert [first.paths.name, second.paths.name] == ["CartPole-v1_1", "CartPole-v1_2"]
    assert first.paths.log.parent == first.paths.models_dir and first.paths.log.is_file()


# ---- Budgets: exact, and a run on its budget ends with an evaluation ------------------------------------------
@pytest.mark.parametrize("episodes", [6, 22])  # 8 envs finish 7 and 23 in the step that reaches these
def test_episodes_is_exact(tmp_path, episodes):
    config = dqn.Settings(episodes=episodes, eval_every=10**6, eval_episodes=2)
    log = dqn.train_and_save(config, tmp_path / "m", tmp_path / "p", progress=False)
    assert [row["episode"] for row in log.rows if row["episode"] != ""] == list(range(1, episodes + 1))
    assert len(log.returns) == episodes
    assert log.last_checkpoint.name == f"episode_{episodes:04d}.keras"
    assert dqn.read_state(log.last_checkpoint)[1]["episodes"] == episodes


@pytest.mark.parametrize("seed", [1, 3])
def test_a_run_ending_on_its_budget_is_evaluated_at_its_last_step(tmp_path, seed):
    config = dataclasses.replace(SMALL, seed=seed, total_steps=1204)  # rounded up to 1208
    log = dqn.train_and_save(config, tmp_path / "m", tmp_path / "p", progress=False)
    episodes = [row for row in log.rows if row["episode"] != ""]
    evaluated = [row["env_steps"] for row in log.rows if row["eval_return"] != ""]
    crossings = [next((r["env_steps"] for r in episodes if r["env_steps"] >= k), None) for k in (400, 800, 1200)]
    assert evaluated == [s for s in crossings if s not in (None, 1208)] + [1208]
    assert log.rows[-1]["env_steps"] == 1208 and dqn.read_state(log.last_checkpoint)[1]["env_steps"] == 1208
    assert [row["episode"] for row in episodes] == list(range(1, len(episodes) + 1))
    assert "rounded up to a multiple of num_envs" in dqn.field_docs(dqn.Settings)["total_steps"]


# ---- Signals around the loop: during set-up, and after the run's last step ------------------------------------
@pytest.mark.parametrize("delay", [0.3, 2.0, 5.0, 8.0])  # (in the interpreter's first milliseconds: Python's own)
def test_a_signal_from_outside_while_the_command_starts_leaves_nothing_or_a_resumable_run(tmp_path, delay):
    """While the modules load, TensorFlow starts or the networks are built: nothing made, or a run that resumes."""
    train = subprocess.Popen([sys.executable, str(SCRIPT), "train", *TINY], cwd=tmp_path, env=headless_env(),
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    time.sleep(delay)
    train.send_signal(signal.SIGINT)
    out, err = train.communicate(timeout=120)
    assert train.returncode in (0, 130) and "Traceback" not in err and not err.strip(), (train.returncode, err)
    run = tmp_path / "models" / "CartPole-v1_1"
    if train.returncode == 0 or not run.exists():  # it had ended, or nothing had been made
        assert train.returncode == 0 or not (tmp_path / "models").exists() and not out
        return
    assert out.strip().splitlines()[-1].endswith("--resume models/CartPole-v1_1"), out
    again = run_cli("train", "--resume", str(run), "--quiet", cwd=tmp_path)
    assert again.returncode == 0 and again.stdout.startswith("resuming CartPole-v1_1 at "), again.stderr


def test_a_signal_in_the_last_step_leaves_the_run_finished(tmp_path, monkeypatch):
    make_envs = dqn.make_envs

    def envs_that_signal_at_the_end(env_id, num_envs):
        envs, steps = make_envs(env_id, num_envs), [0]
        step = envs.step

        def stepping(actions):
            steps[0] += num_envs
            if steps[0] == 800:
                os.kill(os.getpid(), signal.SIGTERM)
            return step(actions)

        envs.step = stepping
        return envs

    monkeypatch.setattr(dqn, "make_envs", envs_that_signal_at_the_end)
    argv = ["train", "--quiet", "--total-steps", "800", "--learning-starts", "256", "--eval-episodes", "2",
            "--models-dir", str(tmp_path / "m"), "--plots-dir", str(tmp_path / "p")]  # fmt: skip
    code, out, err = main_lines(dqn.main, argv)
    assert code == 0 and out[-2].startswith("done: CartPole-v1_1"), (out, err)
    run = tmp_path / "m" / "CartPole-v1_1"
    state = dqn.read_state(run / dqn.read_run_file(run)["latest"])[1]
    assert state["env_steps"] == 800 and state["log"]["last_eval_step"] == 800  # it ended with its evaluation


# ---- TensorBoard: CleanRL's names, one point per name and step, the evaluations too ----------------------------
def scalars(folder) -> dict[str, list[int]]:
    steps: dict[str, list[int]] = {}
    for events in folder.glob("events.out.tfevents.*"):
        for event in tf.compat.v1.train.summary_iterator(str(events)):
            for value in event.summary.value:
                steps.setdefault(value.tag, []).append(event.step)
    return steps


def test_tensorboard_scalars_mean_what_their_names_say(tmp_path):
    ScriptedEnv.script(screen=[500.0], check=[400.0])  # a screen at the threshold, then its check: both logged
    config = dqn.Settings(env_id="Scripted-v0", total_steps=1600, learning_starts=256, eval_every=400,
                          eval_episodes=3, confirm_episodes=5)  # fmt: skip
    log = dqn.train_and_save(config, tmp_path / "m", tmp_path / "p", progress=False, tensorboard=True)
    steps = scalars(log.paths.plots_dir)  # the run's own folder: tensorboard --logdir p shows every run by name
    names = {"charts/episodic_return", "charts/episodic_length", "charts/epsilon", "charts/SPS", "losses/td_loss",
             "losses/mean_max_q", "eval/screen_return", "eval/check_return"}  # fmt: skip
    assert set(steps) == names
    ended = sorted({row["env_steps"] for row in log.rows if row["episode"] != ""})  # 8 episodes end at each
    assert steps["charts/episodic_return"] == steps["charts/episodic_length"] == ended  # one point per step
    assert steps["eval/screen_return"] == [row["env_steps"] for row in log.rows if row["eval_return"] != ""]
    assert steps["eval/check_return"] == [400]
    assert steps["losses/td_loss"] == steps["losses/mean_max_q"] == steps["charts/episodic_return"]  # the last update's


# ---- One checkpoint: its format, its two files from one moment, its run locked before its latest is read ------
def rewrite_record(state, change) -> None:
    with np.load(state, allow_pickle=False) as arrays:
        contents = {name: arrays[name] for name in arrays.files}
    record = json.loads(str(contents["record"]))
    change(record)
    contents["record"] = np.array(json.dumps(record))
    with open(state, "wb") as file:
        np.savez(file, **contents)


def test_a_checkpoint_of_another_format_is_refused_in_one_line_and_still_plays(tmp_path):
    log = dqn.train_and_save(SHORT, tmp_path / "m", tmp_path / "p", progress=False)
    rewrite_record(dqn.state_path(log.last_checkpoint), lambda record: record.pop("format"))  # as before the number
    before = hashes(tmp_path)
    code, out, err = resume_lines([log.last_checkpoint, "--total-steps", "1600"])
    assert code == 2 and len(err) == 1 and not out, (code, out, err)
    assert err[0] == (
        f"error: {log.last_checkpoint} was saved by another version of this script (checkpoint format 1,"
        f" this one reads {dqn.CHECKPOINT_FORMAT}): play can still play it, or train a new run."
    )
    assert hashes(tmp_path) == before
    code, out, err = main_lines(dqn.main, ["play", str(log.last_checkpoint), "--episodes", "1"])
    assert code == 0 and out[-1].startswith("mean return "), (code, out, err)


def test_a_model_and_a_state_from_two_moments_are_never_taken_as_a_pair(tmp_path):
    """kill -9 between a checkpoint's two renames: a newer state beside an older model, and a temporary left over."""
    log = dqn.train_and_save(SMALL, tmp_path / "m", tmp_path / "p", progress=False)
    best, older = log.paths.best, sorted(log.paths.models_dir.glob("episode_*.keras"))[0]
    shutil.copyfile(older, best)  # the model of one moment beside the state of another
    (log.paths.models_dir / f".best.{os.getpid()}.tmp.keras").write_bytes(b"")  # what the killed save was writing
    before = hashes(tmp_path)
    code, out, err = resume_lines([best, "--total-steps", "3200", "--no-early-stop"])
    assert code == 2 and len(err) == 1 and "best.keras and best.state.npz were saved at different moments" in err[0]
    assert hashes(tmp_path) == before
    code, out, err = resume_lines([log.paths.models_dir, "--total-steps", "3200", "--no-early-stop"])
    assert code == 0 and out[0].startswith("resuming CartPole-v1_1 at "), (code, out, err)
    assert not list(log.paths.models_dir.glob(".*.tmp.*"))  # the run's own command cleared the leftover


def test_a_resume_from_an_older_checkpoint_forks_while_another_command_holds_the_run(tmp_path):
    """A fork only reads its source: two at once, or one beside the command that trains the run, both go on."""
    log = dqn.train_and_save(SHORT, tmp_path / "m", tmp_path / "p", progress=False)
    older = log.paths.models_dir / f"episode_{log.checkpoints[0]:04d}.keras"
    held = dqn.lock(log.paths.models_dir)  # the other command: it trains the run, or is a fork still deciding
    try:
        before = hashes(log.paths.models_dir)
        code, out, err = resume_lines([older, "--total-steps", "1600"])
        assert code == 0 and "this resume is a new run, " in out[0], (code, out, err)
        assert hashes(log.paths.models_dir) == before
    finally:
        held.close()
    assert sorted(p.name for p in (tmp_path / "m").iterdir()) == ["CartPole-v1_1", "CartPole-v1_2"]


def test_a_plots_folder_restored_without_its_dotfiles_says_how_to_make_it_the_runs_again(tmp_path):
    log = dqn.train_and_save(SHORT, tmp_path / "m", tmp_path / "p", progress=False)
    (log.paths.plots_dir / dqn.OWNER).unlink()  # cp backup/* plots/RUN: no .owner
    code, out, err = resume_lines([log.paths.models_dir, "--total-steps", "1600"])
    owner = log.paths.plots_dir / dqn.OWNER
    assert code == 0 and f"has no {dqn.OWNER} file (to resume in place, write " in out[0] and "new run" in out[0], out
    owner.write_text(str(log.paths.models_dir.resolve()))  # as the line says
    code, out, err = resume_lines([log.paths.models_dir, "--total-steps", "2400"])
    assert code == 0 and out[0].startswith("resuming CartPole-v1_1 at "), (code, out, err)


def test_a_resume_started_while_its_run_finishes_waits_for_nothing_and_forks_nothing(tmp_path, monkeypatch):
    """The run is locked before its latest checkpoint is read: a command that still holds it refuses the resume."""
    log = dqn.train_and_save(SHORT, tmp_path / "m", tmp_path / "p", progress=False)
    held = dqn.lock(log.paths.models_dir)  # the other command, finishing: it has saved, it still holds the run
    try:
        reads = []
        monkeypatch.setattr(dqn, "read_state", lambda path, read=dqn.read_state: reads.append(path) or read(path))
        code, out, err = resume_lines([log.paths.models_dir, "--total-steps", "1600"])
        assert code == 2 and "in use" in err[0] and not reads, (code, out, err)  # refused before its latest is read
    finally:
        held.close()
    assert sorted(p.name for p in (tmp_path / "m").iterdir()) == ["CartPole-v1_1"]
