"""Beyond CartPole: each env of the README's "Beyond CartPole" trains a few hundred env steps with the defaults and
leaves a best.keras that `play` loads from the run's folder, without being told the env again."""

import sys

import pytest

import dqn_cartpole as dqn

BOX2D = "pip install box2d==2.3.10"  # the one command the README names for LunarLander-v3; .ci/run runs it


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
