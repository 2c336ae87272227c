"""Beyond CartPole: each env of the README's "Beyond CartPole" trains a few hundred env steps with the defaults and
leaves a best.keras that `play` loads from the run's folder, without being told the env again."""

import re
import sys

import pytest

import dqn_cartpole as dqn

BOX2D = "pip install box2d==2.3.10"  # the one command the README names for LunarLander-v3; .ci/run runs it
SHORT = ["--total-steps", "400", "--learning-starts", "256", "--eval-every", "400", "--eval-episodes", "2", "--quiet"]


@pytest.mark.parametrize("env_id", ["Acrobot-v1", "MountainCar-v0", "LunarLander-v3"])
def test_each_env_trains_a_few_hundred_steps_and_play_loads_its_best_model(tmp_path, capsys, env_id):
    if env_id == "LunarLander-v3":
        pytest.importorskip("Box2D", reason=f"LunarLander-v3 needs the optional Box2D ({BOX2D})")
    folders = ["--models-dir", str(tmp_path / "m"), "--plots-dir", str(tmp_path / "p")]
    assert dqn.main(["train", "--env", env_id, *SHORT, *folders]) == 0
    out = capsys.readouterr().out
    assert f"done: {env_id}_1" in out, out
    assert dqn.main(["play", str(tmp_path / "m" / f"{env_id}_1"), "--episodes", "2"]) == 0  # no --env: the run's
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 3 and re.fullmatch(r"mean return \S+ over 2 episodes \(seed \d+\)", lines[-1]), lines


def test_lunarlander_without_box2d_is_refused_in_one_line_that_gives_the_install_command(monkeypatch, capsys):
    # As where Box2D is not installed: importing it fails, and Gymnasium's Box2D envs are imported afresh.
    for name in [name for name in sys.modules if name.startswith("gymnasium.envs.box2d")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "Box2D", None)
    for argv in (["train", "--env", "LunarLander-v3"], ["play", "--random", "--env", "LunarLander-v3"]):
        assert dqn.main(argv) == 2
        out, err = capsys.readouterr()
        assert out == "" and len(err.strip().splitlines()) == 1, err
        assert err.startswith("error: LunarLander-v3 needs Box2D") and BOX2D in err, err
