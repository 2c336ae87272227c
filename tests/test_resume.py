"""An interrupted run, resumed, is the same run: Ctrl-C at any step, --resume, identical CSV and weights."""

import csv
import dataclasses
import json
import os
import signal

import numpy as np
import pytest

import dqn_cartpole as dqn

DEFAULT = dqn.Settings(seed=5, total_steps=3000, eval_every=1000, eval_episodes=3, checkpoint_every=10)
ARTICLE = dataclasses.replace(dqn.ARTICLE, seed=5, total_steps=1200, eval_every=400, eval_episodes=3)


def ctrl_c_at(monkeypatch, env_steps: int | None):
    """Send this process a real SIGINT during the vector step that reaches `env_steps`."""
    make_envs = dqn.make_envs

    def envs_that_interrupt(env_id, num_envs):
        envs = make_envs(env_id, num_envs)
        step, done = envs.step, [0]

        def stepping(actions):
            done[0] += num_envs
            if done[0] == env_steps:
                os.kill(os.getpid(), signal.SIGINT)
            return step(actions)

        envs.step = stepping
        return envs

    monkeypatch.setattr(dqn, "make_envs", envs_that_interrupt)


def rows_without_wall_time(plots) -> list[dict]:
    with open(plots / "training_log.csv", newline="") as f:
        return [{k: v for k, v in row.items() if k != "wall_seconds"} for row in csv.DictReader(f)]


def final_weights(log) -> list[np.ndarray]:
    return dqn.load_q_network(log.last_checkpoint).get_weights()


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    """Each config's run without an interruption: its CSV and final weights."""
    results = {}
    for name, config in (("default", DEFAULT), ("article", ARTICLE)):
        folder = tmp_path_factory.mktemp(name)
        log = dqn.train_and_save(config, folder / "m", folder / "p", progress=False)
        results[name] = rows_without_wall_time(folder / "p"), final_weights(log), log
    return results


def interrupt_points(name: str, log) -> dict[str, int]:
    config = DEFAULT if name == "default" else ARTICLE
    evaluated = [row["env_steps"] for row in log.rows if row["eval_return"] != ""]
    return {
        "before learning starts": config.learning_starts // 2 // config.num_envs * config.num_envs,
        "mid-episode, while learning": (config.total_steps // 2) // config.num_envs * config.num_envs + config.num_envs,
        "right after an evaluation": evaluated[1],
    }


@pytest.mark.parametrize("name", ["default", "article"])
@pytest.mark.parametrize(
    "point", ["before learning starts", "mid-episode, while learning", "right after an evaluation"]
)
def test_an_interrupted_and_resumed_run_equals_the_uninterrupted_one(tmp_path, monkeypatch, uninterrupted, name, point):
    config = DEFAULT if name == "default" else ARTICLE
    expected_rows, expected_weights, log = uninterrupted[name]
    at = interrupt_points(name, log)[point]
    models, plots = tmp_path / "m", tmp_path / "p"
    with monkeypatch.context() as patch:
        ctrl_c_at(patch, at)
        stopped = dqn.train_and_save(config, models, plots, progress=False)
    assert stopped.signal == signal.SIGINT and stopped.rows[-1]["env_steps"] <= at
    resumed = dqn.train_and_save(config, models, plots, resume=stopped.last_checkpoint, progress=False)
    assert rows_without_wall_time(plots) == expected_rows
    assert all(np.array_equal(a, b) for a, b in zip(final_weights(resumed), expected_weights, strict=True))


def test_a_periodic_checkpoint_resumes_exactly_too(tmp_path, uninterrupted):
    expected_rows, expected_weights, _ = uninterrupted["default"]
    models, plots = tmp_path / "m", tmp_path / "p"
    dqn.train_and_save(DEFAULT, models, plots, progress=False)
    periodic = sorted(models.glob("episode_*.keras"))[1]
    for path in (plots / "training_log.csv", *models.glob("best.*")):
        path.unlink()  # resume must not need anything but the checkpoint
    # --overwrite: the later checkpoints of the first go are set aside (an older checkpoint is refused without it)
    resumed = dqn.train_and_save(DEFAULT, models, plots, resume=periodic, overwrite=True, progress=False)
    assert rows_without_wall_time(plots) == expected_rows
    assert all(np.array_equal(a, b) for a, b in zip(final_weights(resumed), expected_weights, strict=True))


def test_the_state_file_holds_the_memory_in_order_and_no_pickle(tmp_path):
    config = dataclasses.replace(DEFAULT, total_steps=1600)
    log = dqn.train_and_save(config, tmp_path / "m", tmp_path / "p", progress=False)
    with np.load(dqn.state_path(log.last_checkpoint), allow_pickle=False) as state:  # arrays and JSON only
        rewards, terminated = state["memory_reward"], state["memory_terminated"]
        assert len(rewards) == 1600 and terminated.dtype == bool
        assert all(state[name].dtype != object for name in state.files)


def test_an_env_whose_state_cannot_be_read_resumes_with_its_episodes_restarted(tmp_path, monkeypatch, capsys):
    config = dataclasses.replace(DEFAULT, total_steps=1200)
    monkeypatch.setattr(dqn, "env_snapshot", lambda run: None)  # as for an env without a readable `state`
    log = dqn.train_and_save(config, tmp_path / "m", tmp_path / "p", progress=False)
    capsys.readouterr()
    more = dataclasses.replace(config, total_steps=1600)
    resumed = dqn.train_and_save(more, tmp_path / "m", tmp_path / "p", resume=log.last_checkpoint, progress=False)
    assert capsys.readouterr().out.count("could not be restored; they restart") == 1
    assert resumed.rows[: len(log.rows)] == log.rows and len(resumed.rows) > len(log.rows)


@pytest.mark.parametrize(
    "change, expected",
    [
        (["--hidden-units", "32"], "its saved state does not fit this run"),
        (["--env", "Acrobot-v1"], "maps (4,) to (2,), but Acrobot-v1 needs (6,) to (3,)"),
        ("edit", "is not a resume state written by this script"),
        (["--num-envs", "48", "--train-every", "48"], "800 env steps are not a multiple of it"),
    ],
)
def test_a_state_that_does_not_fit_is_refused_in_one_line_and_nothing_is_lost(tmp_path, capsys, change, expected):
    config = dataclasses.replace(DEFAULT, total_steps=800, learning_starts=256)
    log = dqn.train_and_save(config, tmp_path / "m", tmp_path / "p", progress=False)
    before = {path: path.read_bytes() for path in tmp_path.rglob("*") if path.is_file()}
    argv = ["train", "--resume", str(log.last_checkpoint), "--plots-dir", str(tmp_path / "p"), "--quiet"]
    if change == "edit":
        state = dqn.state_path(log.last_checkpoint)
        state.write_bytes(state.read_bytes()[:1000])
        before[state] = state.read_bytes()
    else:
        argv += change
    capsys.readouterr()
    assert dqn.main(argv) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and expected in err
    assert {path: path.read_bytes() for path in tmp_path.rglob("*") if path.is_file()} == before


def test_a_run_resumed_with_another_number_of_envs_restarts_its_episodes_and_keeps_learning(tmp_path, capsys):
    config = dataclasses.replace(DEFAULT, total_steps=1600, learning_starts=256)
    log = dqn.train_and_save(config, tmp_path / "m", tmp_path / "p", progress=False)
    iterations = int(np.load(dqn.state_path(log.last_checkpoint))["optimizer_0"])
    capsys.readouterr()
    fewer = dataclasses.replace(config, num_envs=4, total_steps=2400)  # train_every 8 is two steps of 4 envs
    resumed = dqn.train_and_save(fewer, tmp_path / "m", tmp_path / "p", resume=log.last_checkpoint, progress=False)
    assert "they restart" in capsys.readouterr().out
    later = int(np.load(dqn.state_path(resumed.last_checkpoint))["optimizer_0"])
    assert later - iterations == (2400 - 1600) // 8 * 4  # a call of 4 gradient steps every 8 env steps, as before


def test_a_state_from_before_target_sync_every_went_resumes_if_it_updated_every_step(tmp_path):
    config = dataclasses.replace(DEFAULT, total_steps=400)
    log = dqn.train_and_save(config, tmp_path / "m", tmp_path / "p", progress=False)
    state = dqn.state_path(log.last_checkpoint)

    def saved_with(every: int) -> None:  # the record as older versions wrote it, with the removed field
        with np.load(state, allow_pickle=False) as arrays:
            contents = {name: arrays[name] for name in arrays.files}
        record = json.loads(str(contents["record"]))
        record["config"]["target_sync_every"] = every
        contents["record"] = np.array(json.dumps(record))
        with open(state, "wb") as file:
            np.savez(file, **contents)

    saved_with(1)
    assert dqn.resume_config(log.last_checkpoint) == log.config
    saved_with(50)
    with pytest.raises(ValueError, match="updates its target network every few steps"):
        dqn.resume_config(log.last_checkpoint)
