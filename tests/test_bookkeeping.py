"""Resume, budgets, the final evaluation and TensorBoard do what they say, on every path (issue 19)."""

import shutil

import pytest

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


def test_target_sync_every_says_it_counts_gradient_steps():
    assert "Gradient steps (not env steps)" in dqn.field_docs(dqn.Settings)["target_sync_every"]
