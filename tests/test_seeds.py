"""Seeds: independent streams per run seed, and disjoint env seeds for training, screen, check and play."""

import numpy as np
import pytest

import dqn_cartpole as dqn

BLOCK = 2**32


def training_seeds(seed: int, num_envs: int = 8) -> set[int]:
    """The seeds new_run resets its envs with (it passes them to the vector env's reset)."""
    captured = []
    make_envs = dqn.make_envs

    def recording(env_id, n):
        envs = make_envs(env_id, n)
        reset = envs.reset
        envs.reset = lambda seed=None, options=None: captured.extend(seed) or reset(seed=seed, options=options)
        return envs

    dqn.make_envs = recording
    try:
        dqn.new_run(dqn.Config(seed=seed, num_envs=num_envs))
    finally:
        dqn.make_envs = make_envs
    return set(captured)


def evaluation_seeds(seed: int, use: str, count: int) -> set[int]:
    """An evaluation of `count` envs starts from eval_seed; an env loop (no NumPy vector env) seeds env i with +i."""
    return set(range(dqn.eval_seed(seed, use), dqn.eval_seed(seed, use) + count))


@pytest.mark.parametrize("seed", [0, 1, 7, 123_456, 2**32 - 1])
def test_training_screen_check_and_play_never_share_an_env_seed(seed):
    train = training_seeds(seed) if seed < 2**31 else set()
    screen, check = evaluation_seeds(seed, "screen", 1000), evaluation_seeds(seed, "check", 1000)
    play = set(range(dqn.PLAY_SEED, dqn.PLAY_SEED + 1000))  # `play` from its default seed on
    assert len(train) == (8 if seed < 2**31 else 0)
    # Each use lies inside its own block of 2**32 seeds, so no two can meet, for any run seed.
    assert all(s < BLOCK for s in train)
    assert all(BLOCK <= s < 2 * BLOCK for s in screen)
    assert all(2 * BLOCK <= s < 3 * BLOCK for s in check)
    assert all(3 * BLOCK <= s < 4 * BLOCK for s in play)
    assert dqn.SEED_BLOCKS == {"screen": 1, "check": 2, "play": 3} and dqn.PLAY_SEED == 3 * BLOCK


def test_different_run_seeds_share_no_env_stream():
    seeds = [
        training_seeds(s) | evaluation_seeds(s, "screen", 10) | evaluation_seeds(s, "check", 100) for s in range(5)
    ]
    for a in range(5):
        for b in range(a + 1, 5):
            assert not seeds[a] & seeds[b]


def test_a_runs_screens_are_played_from_its_screen_seed(tmp_path):
    """The last evaluation, at the budget's end, is of the network in the last checkpoint: replayed from
    eval_seed(seed, "screen") it gives the logged screen, before and after a resume."""
    config = dqn.Settings(seed=4, total_steps=600, learning_starts=256, eval_every=10**6, eval_episodes=4)
    log = dqn.train_and_save(config, tmp_path / "m", tmp_path / "p", progress=False)
    resumed = dqn.train_and_save(dqn.Settings(**vars(config) | {"total_steps": 1200}), resume=log.last_checkpoint,
                                 progress=False)  # fmt: skip
    for run in (log, resumed):
        policy = dqn.greedy_policy(dqn.load_q_network(run.last_checkpoint))
        envs = dqn.evaluation_envs("CartPole-v1", 4)
        assert run.rows[-1]["eval_return"] == np.mean(dqn.run_episodes(policy, envs, dqn.eval_seed(4, "screen")))


def test_the_same_seed_builds_the_same_network_and_a_different_one_another():
    weights = [
        dqn.new_run(dqn.Config(seed=s, num_envs=1, train_every=1)).agent.q_network.get_weights() for s in (3, 3, 4)
    ]
    assert all(np.array_equal(a, b) for a, b in zip(weights[0], weights[1]))
    assert not all(np.array_equal(a, b) for a, b in zip(weights[0], weights[2]))
