"""Parallel envs with same-step autoreset: what the loop stores when an episode ends."""

import gymnasium as gym
import numpy as np

import dqn_cartpole as dqn


def run_with_time_limit(max_steps: int, total_steps: int) -> dqn.Run:
    """One env with a short time limit, no learning: the loop only acts and stores."""
    config = dqn.Config(num_envs=1, train_every=1, learning_starts=10**6, memory_size=10**4, total_steps=total_steps)
    run = dqn.new_run(config)
    envs = gym.make_vec("CartPole-v1", 1, vectorization_mode="sync", max_episode_steps=max_steps,
                        vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP})  # fmt: skip
    run.envs = gym.wrappers.vector.RecordEpisodeStatistics(envs)
    run.states, _ = run.envs.reset(seed=123)
    dqn.train(run)
    return run


def replay(transitions, max_steps: int):
    """The same actions in a plain env from the same seed: the true observations, step by step."""
    env = gym.make("CartPole-v1", max_episode_steps=max_steps)
    state, _ = env.reset(seed=123)
    for t in transitions:
        np.testing.assert_array_equal(t.state, state)
        next_state, _, terminated, truncated, _ = env.step(t.action)
        yield t, next_state, terminated, truncated
        state = env.reset()[0] if terminated or truncated else next_state


def test_a_truncated_transition_keeps_the_last_observation_and_is_not_terminal():
    run = run_with_time_limit(max_steps=5, total_steps=30)
    ends = 0
    for t, true_next, terminated, truncated in replay(run.memory.transitions, 5):
        np.testing.assert_array_equal(t.next_state, true_next)  # the pre-reset observation
        assert t.terminated == terminated
        ends += truncated
    assert ends >= 3  # several time limits were hit, each stored with terminated False


def test_a_terminated_transition_is_stored_as_terminal():
    run = run_with_time_limit(max_steps=500, total_steps=300)
    terminal = 0
    for t, true_next, terminated, _ in replay(run.memory.transitions, 500):
        np.testing.assert_array_equal(t.next_state, true_next)
        assert t.terminated == terminated
        terminal += terminated
    assert terminal >= 3 and sum(t.terminated for t in run.memory.transitions) == terminal


def test_finished_episodes_reach_the_bookkeeping_with_their_returns_and_lengths():
    class Seen(dqn.Bookkeeping):
        def __init__(self):
            super().__init__()
            self.lengths = []

        def episodes_finished(self, run, returns, lengths, epsilon):
            super().episodes_finished(run, returns, lengths, epsilon)
            self.lengths.extend(lengths.tolist())

    run = dqn.new_run(dqn.Config(num_envs=4, train_every=4, learning_starts=10**6, total_steps=400))
    seen = dqn.train(run, Seen())
    assert len(seen.returns) == run.episodes >= 10
    assert seen.returns == [float(n) for n in seen.lengths]  # CartPole pays 1 per step
    assert sum(seen.lengths) <= run.env_steps


def balancing_policy(seed: int):
    """Pushes the pole upright with a few random pushes: episodes that fall at all lengths, and some that reach 500."""
    rng = np.random.default_rng(seed)

    def policy(states):
        push = (states[:, 2] + 0.5 * states[:, 3] + 0.01 * states[:, 1] > 0).astype(np.int64)
        return np.where(rng.random(len(states)) < 0.08, 1 - push, push)

    return policy


def pushing(states):
    """Push towards the side the pole leans to: the same action for the same state, every time."""
    return (states[:, 2] + 0.5 * states[:, 3] > 0).astype(np.int64)


def test_run_episodes_plays_one_episode_in_each_env_from_one_seed_and_counts_it_to_its_end():
    envs = dqn.evaluation_envs("CartPole-v1", 16)
    assert isinstance(envs, gym.vector.VectorEnv) and envs.num_envs == 16
    returns = dqn.run_episodes(balancing_policy(0), envs, seed=5)
    assert len(returns) == 16 and 500.0 in returns and min(returns) < 300 and len(set(returns)) > 2
    assert dqn.run_episodes(balancing_policy(0), envs, seed=5) == returns  # one reset(seed) starts them all
    assert dqn.run_episodes(balancing_policy(0), envs, seed=6) != returns
    # Each return is that episode's alone: replayed in a single env from the same first state, a policy that
    # decides by the state alone falls at the same step (an ended env steps on with the others, unseen).
    first, _ = envs.reset(seed=7)
    quick = lambda states: np.ones(len(states), np.int64)  # noqa: E731 - always push right: 8 to 12 steps
    returns = dqn.run_episodes(quick, envs, seed=7)
    for state, episode_return in zip(first, returns):
        env = dqn.make_single_env("CartPole-v1")
        env.reset(seed=0)
        env.unwrapped.state = np.array(state, np.float64)
        steps, done = 0, False
        while not done:
            _, _, terminated, truncated, _ = env.step(1)
            steps, done = steps + 1, terminated or truncated
        assert episode_return == steps
    assert len(set(returns)) > 1


def test_a_longer_time_limit_frames_and_an_env_without_a_numpy_vector_version():
    assert max(dqn.run_episodes(pushing, dqn.evaluation_envs("CartPole-v1", 3, max_steps=700), seed=1)) == 700.0
    frames = []
    drawn = dqn.evaluation_envs("CartPole-v1", 2, render_mode="rgb_array")
    returns = dqn.run_episodes(lambda s: np.zeros(len(s), np.int64), drawn, seed=1, frames=frames)
    assert len(frames) == returns[0] + 1 and frames[0].shape == (400, 600, 3)  # the first episode, from its start
    acrobot = dqn.evaluation_envs("Acrobot-v1", 3, max_steps=50)  # no NumPy vector env: Gymnasium's loop of envs
    assert dqn.run_episodes(lambda s: np.zeros(len(s), np.int64), acrobot, seed=1) == [-50.0] * 3
