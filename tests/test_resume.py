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


def rows_without_wall_time(log) -> list[dict]:
    with open(log.paths.log, newline="") as f:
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
        results[name] = rows_without_wall_time(log), final_weights(log), log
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
    before = set(models.rglob("*")) | set(plots.rglob("*"))
    resumed = dqn.train_and_save(config, resume=stopped.last_checkpoint, progress=False)
    assert stopped.paths.name == resumed.paths.name == "CartPole-v1_1"  # the same run, in its own folders:
    assert resumed.paths.models_dir.resolve() == stopped.paths.models_dir.resolve()
    assert resumed.paths.plots_dir.resolve() == stopped.paths.plots_dir.resolve()
    assert sorted(p.name for p in models.iterdir()) == ["CartPole-v1_1"] == sorted(p.name for p in plots.iterdir())
    assert before <= set(models.rglob("*")) | set(plots.rglob("*"))
    assert rows_without_wall_time(resumed) == expected_rows
    assert all(np.array_equal(a, b) for a, b in zip(final_weights(resumed), expected_weights, strict=True))


def test_a_periodic_checkpoint_resumes_exactly_too(tmp_path, uninterrupted):
    expected_rows, expected_weights, _ = uninterrupted["default"]
    first = dqn.train_and_save(DEFAULT, tmp_path / "m", tmp_path / "p", progress=False)
    periodic = sorted(first.paths.models_dir.glob("episode_*.keras"))[1]
    for path in (first.paths.log, *first.paths.models_dir.glob("best.*")):
        path.unlink()  # resume must not need anything but the checkpoint
    resumed = dqn.train_and_save(DEFAULT, resume=periodic, progress=False)  # an older checkpoint: a new run
    assert resumed.paths.name == "CartPole-v1_2" and resumed.paths.models_dir.parent == tmp_path / "m"
    assert rows_without_wall_time(resumed) == expected_rows
    assert all(np.array_equal(a, b) for a, b in zip(final_weights(resumed), expected_weights, strict=True))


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
