"""The real thing: the default configuration learns CartPole-v1, and its best.keras holds up."""

import numpy as np

from dqn_cartpole import PLAY_SEED, Settings, play, train_and_save


def test_the_default_config_solves_cartpole_and_its_best_model_holds_up(tmp_path):
    log = train_and_save(Settings(seed=0), tmp_path / "m", tmp_path / "p", progress=True)
    assert log.solved_step is not None, f"not solved; best screen {log.standing.best_screen}"
    assert log.solved_step <= 60_000 and log.standing.best_check >= 475  # best.keras passed its own 100-episode check
    # "Solved" as CartPole-v1 means it: mean return >= 475 over 100 episodes, on seeds training never used.
    returns = play(str(log.paths.best), episodes=100, seed=PLAY_SEED, echo=lambda line: None)
    assert np.mean(returns) >= 475
