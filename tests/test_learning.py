"""The real thing: the default configuration learns CartPole-v1, and its best.keras holds up."""

import numpy as np

from dqn_cartpole import PLAY_SEED, Config, play, train


def test_the_default_config_solves_cartpole_and_its_best_model_holds_up(tmp_path):
    result = train(Config(seed=0), tmp_path / "m", tmp_path / "p", progress=False)
    assert result.solved_step is not None, f"not solved; best evaluation {result.best_eval}"
    assert result.solved_step <= 60_000
    # "Solved" as CartPole-v1 means it: mean return >= 475 over 100 episodes, on unseen seeds.
    returns = play(str(tmp_path / "m" / "best.keras"), episodes=100, seed=PLAY_SEED, echo=lambda line: None)
    assert np.mean(returns) >= 475
