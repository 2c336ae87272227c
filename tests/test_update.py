import keras
import numpy as np

from dqn_cartpole import DQN, Batch, Config, make_env, restore, save_checkpoint, td_targets, train


def test_td_target_drops_the_bootstrap_only_on_terminal_states():
    rewards = np.array([1.0, 1.0, 0.5], np.float32)
    # first: the pole fell (terminated); second: the 500-step limit (truncated, so not
    # terminal in the stored transition); third: an ordinary step.
    terminated = np.array([1.0, 0.0, 0.0], np.float32)
    next_q = np.array([[2.0, 5.0], [3.0, 4.0], [-1.0, -2.0]], np.float32)
    targets = td_targets(rewards, terminated, next_q, gamma=0.9).numpy()
    np.testing.assert_allclose(targets, [1.0, 1.0 + 0.9 * 4.0, 0.5 + 0.9 * -1.0])


def make_agent(**overrides) -> DQN:
    env = make_env("CartPole-v1")
    return DQN(env.observation_space, env.action_space, Config(**overrides))


def fixed_batch(size: int = 32) -> Batch:
    rng = np.random.default_rng(0)
    return Batch(
        states=rng.normal(size=(size, 4)).astype(np.float32),
        actions=rng.integers(2, size=size).astype(np.int32),
        rewards=np.ones(size, np.float32),
        next_states=rng.normal(size=(size, 4)).astype(np.float32),
        terminated=(rng.random(size) < 0.2).astype(np.float32),
    )


def repeat(batch: Batch, times: int) -> Batch:
    return Batch(*(np.stack([field] * times) for field in batch))


def train_on(agent: DQN, batch: Batch, steps: int) -> None:
    """`steps` gradient steps on the same batch, in one call."""
    agent.train(repeat(batch, steps), batch.states)


def test_the_train_step_lowers_the_td_loss_on_a_fixed_batch():
    agent = make_agent(target_sync_every=10_000)
    batch = fixed_batch()
    before = float(agent.td_loss(batch))
    train_on(agent, batch, 20)
    after = float(agent.td_loss(batch))
    assert after < 0.8 * before


def test_a_train_call_returns_the_greedy_actions_of_the_network_it_updated():
    agent = make_agent(target_sync_every=10_000)
    batch = fixed_batch()
    before = agent.greedy_actions(batch.states)
    _, actions = agent.train(repeat(batch, 20), batch.states)
    after = agent.greedy_actions(batch.states)
    assert (before != after).any()  # the update changed some greedy actions...
    np.testing.assert_array_equal(actions, after)  # ...and the call returned the new ones


def weights_equal(a, b) -> bool:
    return all(np.array_equal(x, y) for x, y in zip(a.get_weights(), b.get_weights(), strict=True))


def test_a_soft_update_moves_the_target_a_tau_sized_step_towards_the_online_network():
    agent = make_agent(target_sync_every=1, target_tau=0.25)
    before = [w.copy() for w in agent.target_network.get_weights()]
    train_on(agent, fixed_batch(), 1)
    for old, online, new in zip(before, agent.q_network.get_weights(), agent.target_network.get_weights()):
        np.testing.assert_allclose(new, 0.25 * online + 0.75 * old, rtol=1e-5, atol=1e-7)


def test_the_target_network_changes_only_on_sync():
    agent = make_agent(target_sync_every=5, target_tau=1.0)
    initial_target = [w.copy() for w in agent.target_network.get_weights()]
    train_on(agent, fixed_batch(), 4)  # gradient steps 1-4: no sync yet
    assert all(np.array_equal(w, v) for w, v in zip(agent.target_network.get_weights(), initial_target))
    assert not weights_equal(agent.q_network, agent.target_network)
    train_on(agent, fixed_batch(), 1)  # step 5: hard copy
    assert weights_equal(agent.q_network, agent.target_network)
    train_on(agent, fixed_batch(), 2)  # steps 6-7: the online network moves on alone
    assert not weights_equal(agent.q_network, agent.target_network)


def test_a_checkpoint_restores_weights_target_network_and_optimizer_exactly(tmp_path):
    agent = make_agent(target_sync_every=7, target_tau=1.0)
    train_on(agent, fixed_batch(), 10)  # the online network is now 3 steps ahead of its target
    save_checkpoint(tmp_path / "c.keras", agent, {"episode": 4, "env_steps": 80})
    fresh = make_agent(target_sync_every=7, target_tau=1.0)
    progress = restore(fresh, tmp_path / "c.keras", make_env("CartPole-v1"))
    assert progress == {"episode": 4, "env_steps": 80}
    assert weights_equal(agent.q_network, fresh.q_network)
    assert weights_equal(agent.target_network, fresh.target_network)
    assert not weights_equal(fresh.q_network, fresh.target_network)
    for saved, restored in zip(agent.optimizer.variables, fresh.optimizer.variables, strict=True):
        np.testing.assert_array_equal(saved.numpy(), restored.numpy())


def test_any_env_with_a_flat_box_and_discrete_actions_trains(tmp_path):
    config = Config(env_id="Acrobot-v1", total_steps=4096, learning_starts=256, eval_every=10**6)
    result = train(config, tmp_path / "m", tmp_path / "p", progress=False)
    model = keras.models.load_model(result.last_checkpoint)
    assert model.input_shape == (None, 6) and model.output_shape == (None, 3)  # Acrobot: 6 numbers, 3 actions
    assert result.rows and result.rows[-1]["loss"] != ""
