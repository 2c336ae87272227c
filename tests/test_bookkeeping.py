"""Resume, budgets, the final evaluation and TensorBoard do what they say, on every path (issue 19)."""

import dataclasses
import os
import shutil
import signal

import numpy as np
import pytest
import tensorflow as tf

import dqn_cartpole as dqn

SMALL = dqn.Settings(seed=1, total_steps=2400, learning_starts=256, eval_every=400, eval_episodes=2, checkpoint_every=5)


def files(folder) -> dict:
    return {path: path.read_bytes() for path in folder.rglob("*") if path.is_file()}


def main_lines(argv, capsys) -> tuple[int, list[str], list[str]]:
    capsys.readouterr()
    code = dqn.main(argv)
    out, err = capsys.readouterr()
    return code, out.strip().splitlines(), err.strip().splitlines()


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A run that ended on its budget, and a copy of its folders to spoil."""
    folder = tmp_path_factory.mktemp("finished")
    log = dqn.train_and_save(SMALL, folder / "m", folder / "p", progress=False)
    return folder, log


def copy_of(finished, tmp_path):
    folder, log = finished
    shutil.copytree(folder, tmp_path, dirs_exist_ok=True)
    return tmp_path / "m", tmp_path / "p", log


# 1. An older checkpoint: refused, or with --overwrite the later files set aside; the summary agrees with best.keras.
def test_resuming_an_older_checkpoint_is_refused_or_sets_the_later_run_aside(finished, tmp_path, capsys):
    models, plots, log = copy_of(finished, tmp_path)
    older = sorted(models.glob("episode_*.keras"))[1]
    before = files(tmp_path)
    argv = ["train", "--resume", str(older), "--plots-dir", str(plots), "--quiet", "--total-steps", "1400"]
    code, _, err = main_lines(argv, capsys)
    assert code == 2 and len(err) == 1 and "--overwrite" in err[0] and "--models-dir" in err[0], err
    assert files(tmp_path) == before  # nothing moved or written

    code, out, err = main_lines([*argv, "--overwrite"], capsys)
    assert code == 0, err
    assert older.read_bytes() == before[older]  # the checkpoint resumed from is never overwritten
    aside = [path for path in models.iterdir() if path.is_dir()]
    names = [path.name for path in before if path.parent == models]  # episode_NNNN.keras and .state.npz
    later = {name for name in names if name.startswith("best.") or name[:12] > older.name[:12]}
    assert len(aside) == 1 and {path.name for path in aside[0].iterdir()} == later  # the later run, kept whole
    assert "episode_0035.keras" in later and "best.keras" in later
    done = next(line for line in out if line.startswith("done:"))
    if (models / "best.keras").is_file():  # a better evaluation came after the resume and wrote it
        assert done.endswith(f"-> {models / 'best.keras'}")
    else:
        assert "not in" in done


def test_resuming_into_another_folder_brings_its_best_model_along(finished, tmp_path, capsys):
    folder, log = finished
    elsewhere = tmp_path / "m2"
    argv = ["train", "--resume", str(log.last_checkpoint), "--models-dir", str(elsewhere),
            "--plots-dir", str(tmp_path / "p"), "--quiet", "--total-steps", "2600"]  # fmt: skip
    code, out, err = main_lines(argv, capsys)
    assert code == 0, err
    assert dqn.file_digest(elsewhere / "best.keras") is not None
    assert out[0].endswith(f"-> {elsewhere / 'best.keras'}")


def test_a_resume_where_no_episode_finishes_keeps_the_checkpoint_it_resumed_from(finished, tmp_path):
    models, plots, log = copy_of(finished, tmp_path)
    resumed_from = models / log.last_checkpoint.name
    before = resumed_from.read_bytes(), dqn.state_path(resumed_from).read_bytes()
    more = dataclasses.replace(SMALL, total_steps=log.last_eval_step + 8)  # one more vector step
    again = dqn.train_and_save(more, models, plots, resume=resumed_from, progress=False)
    assert (resumed_from.read_bytes(), dqn.state_path(resumed_from).read_bytes()) == before
    assert again.last_checkpoint != resumed_from and again.last_checkpoint.is_file()


def test_a_resume_already_at_its_budget_is_refused(finished, tmp_path, capsys):
    models, plots, log = copy_of(finished, tmp_path)
    before = files(tmp_path)
    code, _, err = main_lines(["train", "--resume", str(models / log.last_checkpoint.name), "--quiet",
                               "--plots-dir", str(plots)], capsys)  # fmt: skip
    assert code == 2 and len(err) == 1 and "already at the budget" in err[0], err
    assert files(tmp_path) == before


# 2. Every run that ends on its budget ends with an evaluation of its last network, logged at that env step.
@pytest.mark.parametrize("seed", [1, 3])
def test_a_run_ending_on_its_budget_is_evaluated_at_its_last_step(tmp_path, seed):
    config = dataclasses.replace(SMALL, seed=seed, total_steps=1204)  # rounded up to 1208
    log = dqn.train_and_save(config, tmp_path / "m", tmp_path / "p", progress=False)
    evaluated = [row["env_steps"] for row in log.csv_rows() if row["eval_return"] != ""]
    crossings = [next((r["env_steps"] for r in log.rows if r["env_steps"] >= k), None) for k in (400, 800, 1200)]
    assert evaluated == [s for s in crossings if s not in (None, 1208)] + [1208] and log.last_eval_step == 1208
    assert [row["episode"] for row in log.rows] == list(range(1, len(log.rows) + 1))  # log.rows: episodes only


# 3. A resumed run that had passed its check: its stop is kept unless --no-early-stop, its rates are the solved_* ones.
@pytest.fixture
def always_solved(monkeypatch):
    agents = []
    make_agent = dqn.DQN
    monkeypatch.setattr(dqn, "DQN", lambda *args: agents.append(make_agent(*args)) or agents[-1])
    monkeypatch.setattr(dqn, "run_episodes", lambda policy, envs, seeds, frames=None: [500.0] * len(envs))
    return agents


def test_resuming_a_passed_run_says_which_rates_it_trains_with(tmp_path, always_solved, capsys):
    config = dataclasses.replace(SMALL, total_steps=1600)
    log = dqn.train_and_save(config, tmp_path / "m", tmp_path / "p", progress=False)
    assert log.passed_check and log.stop  # it stopped early, at the first evaluation
    with pytest.raises(ValueError, match="pass --no-early-stop"):
        dqn.train_and_save(config, tmp_path / "m", tmp_path / "p", resume=log.last_checkpoint, progress=False)

    capsys.readouterr()
    on = dataclasses.replace(config, early_stop=False, learning_rate=0.005)
    dqn.train_and_save(on, tmp_path / "m", tmp_path / "p", resume=log.last_checkpoint, progress=False)
    rates = f"trains on with learning rate {config.solved_learning_rate:g} and target tau {config.solved_target_tau:g}"
    assert rates in capsys.readouterr().out and config.solved_learning_rate != 0.005
    assert np.isclose(always_solved[-1].optimizer.learning_rate.numpy(), config.solved_learning_rate)  # the state wins

    faster = dataclasses.replace(on, solved_learning_rate=2e-4, total_steps=2400)
    again = dqn.train_and_save(faster, tmp_path / "m", tmp_path / "p", resume=log.last_checkpoint, progress=False,
                               overwrite=True)  # fmt: skip
    assert np.isclose(always_solved[-1].optimizer.learning_rate.numpy(), 2e-4) and again.passed_check


# 4. Budgets are exact: --episodes N gives N rows and N counted episodes; --total-steps rounds up to whole steps.
@pytest.mark.parametrize("episodes", [6, 22])  # 8 envs finish 7 and 23 in the step that reaches these
def test_episodes_is_exact(tmp_path, episodes):
    config = dqn.Settings(episodes=episodes, eval_every=10**6, eval_episodes=2)
    log = dqn.train_and_save(config, tmp_path / "m", tmp_path / "p", progress=False)
    assert [row["episode"] for row in log.rows] == list(range(1, episodes + 1))
    assert log.last_checkpoint.name == f"episode_{episodes:04d}.keras"
    assert dqn.load_state(log.last_checkpoint)[1]["episodes"] == episodes


def test_total_steps_rounds_up_to_whole_vector_steps_and_says_so(tmp_path):
    log = dqn.train_and_save(dqn.Settings(total_steps=1001, eval_episodes=2), tmp_path / "m", tmp_path / "p",
                             progress=False)  # fmt: skip
    assert dqn.load_state(log.last_checkpoint)[1]["env_steps"] == 1008
    assert "rounded up to a multiple of num_envs" in dqn.field_docs(dqn.Settings)["total_steps"]


# 5. A checkpoint's model and state belong together.
def test_a_model_and_a_state_from_different_saves_are_refused(finished, tmp_path, capsys):
    models, plots, log = copy_of(finished, tmp_path)
    last = models / log.last_checkpoint.name
    shutil.copyfile(sorted(models.glob("episode_*.keras"))[1], last)  # as a kill between the two saves would leave
    before = files(tmp_path)
    code, _, err = main_lines(["train", "--resume", str(last), "--total-steps", "4000", "--quiet",
                               "--plots-dir", str(plots)], capsys)  # fmt: skip
    assert code == 2 and len(err) == 1 and "are from different saves" in err[0], err
    assert files(tmp_path) == before


# 6. TensorBoard: CleanRL's names with CleanRL's meanings, the loss once per update, the evaluations too.
def scalars(folder) -> dict[str, list[int]]:
    steps: dict[str, list[int]] = {}
    for events in folder.glob("events.out.tfevents.*"):
        for event in tf.compat.v1.train.summary_iterator(str(events)):
            for value in event.summary.value:
                steps.setdefault(value.tag, []).append(event.step)
    return steps


def test_tensorboard_scalars_mean_what_their_names_say(tmp_path):
    log = dqn.train_and_save(SMALL, tmp_path / "m", tmp_path / "p", progress=False, tensorboard=str(tmp_path / "tb"))
    steps = scalars(tmp_path / "tb")
    assert len(steps["charts/episodic_return"]) == len(steps["charts/episodic_length"]) == len(log.rows)
    updates = steps["losses/td_loss"]  # a call every train_every env steps once learning_starts transitions are in
    assert updates == list(range(SMALL.learning_starts, log.last_eval_step + 1, SMALL.train_every))
    assert steps["losses/mean_max_q"] == updates and "losses/q_values" not in steps
    assert steps["eval/screen_return"] == [row["env_steps"] for row in log.csv_rows() if row["eval_return"] != ""]


# 7. A resume from best.keras keeps that episode's periodic checkpoint and its plot mark.
def test_best_keras_is_saved_after_its_steps_periodic_checkpoint(tmp_path):
    config = dataclasses.replace(SMALL, total_steps=1200, checkpoint_every=1)
    log = dqn.train_and_save(config, tmp_path / "m", tmp_path / "p", progress=False)
    best_state = dqn.load_state(tmp_path / "m" / "best.keras")[1]
    assert best_state["episodes"] in best_state["log"]["checkpoints"]
    (tmp_path / "m2").mkdir()
    for name in ("best.keras", "best.state.npz"):
        shutil.copyfile(tmp_path / "m" / name, tmp_path / "m2" / name)
    more = dataclasses.replace(config, total_steps=1600)
    again = dqn.train_and_save(more, tmp_path / "m2", tmp_path / "p2", resume=tmp_path / "m2" / "best.keras",
                               progress=False)  # fmt: skip
    assert log.best_episode in again.checkpoints


# 8. A signal during the run's set-up or its saves still ends with a checkpoint, the CSV and the plot.
def test_a_signal_during_set_up_still_saves_a_resumable_checkpoint(tmp_path, monkeypatch):
    make_run = dqn.new_run

    def interrupted_set_up(config):
        os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C while TensorFlow builds the networks
        return make_run(config)

    monkeypatch.setattr(dqn, "new_run", interrupted_set_up)
    log = dqn.train_and_save(SMALL, tmp_path / "m", tmp_path / "p", progress=False)
    assert log.signal == signal.SIGINT and log.last_checkpoint.name == "episode_0000.keras"
    assert dqn.load_state(log.last_checkpoint)[1]["env_steps"] == 0
    assert (tmp_path / "p" / "training_log.csv").is_file() and (tmp_path / "p" / "rewards.png").is_file()
