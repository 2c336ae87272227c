"""The TD target, the compiled update and the target network."""

import os
import subprocess
import sys

import keras
import numpy as np
from conftest import ROOT

from dqn_cartpole import DQN, Batch, Config, Settings, td_targets, train_and_save


def test_td_target_drops_the_bootstrap_only_on_terminal_states():
    rewards = np.array([1.0, 1.0, 0.5], np.float32)
    # first: the pole fell (terminated); second: the 500-step limit (truncated, so not
    # terminal in the stored transition); third: an ordinary step.
    terminated = np.array([1.0, 0.0, 0.0], np.float32)
    next_q = np.array([[2.0, 5.0], [3.0, 4.0], [-1.0, -2.0]], np.float32)
    targets = td_targets(rewards, terminated, next_q, gamma=0.9).numpy()
    np.testing.assert_allclose(targets, [1.0, 1.0 + 0.9 * 4.0, 0.5 + 0.9 * -1.0])


def test_double_dqn_scores_the_online_networks_choice_with_the_target_network():
    rewards, terminated = np.zeros(2, np.float32), np.zeros(2, np.float32)
    next_q_target = np.array([[1.0, 3.0], [4.0, 2.0]], np.float32)  # the target network prefers 1, then 0
    next_q_online = np.array([[5.0, 0.0], [0.0, 5.0]], np.float32)  # the online network prefers 0, then 1
    plain = td_targets(rewards, terminated, next_q_target, gamma=1.0).numpy()
    double = td_targets(rewards, terminated, next_q_target, gamma=1.0, next_q_online=next_q_online).numpy()
    np.testing.assert_allclose(plain, [3.0, 4.0])  # max of the target network
    np.testing.assert_allclose(double, [1.0, 2.0])  # the target's value of the online argmax, never the online value


def test_the_double_dqn_loss_uses_the_online_network_for_the_next_action():
    plain, double, other = make_agent(double_dqn=False), make_agent(double_dqn=True), make_agent()
    for agent in (plain, double):  # the same online network, and a target network that differs from it
        agent.q_network.set_weights(plain.q_network.get_weights())
        agent.target_network.set_weights(other.q_network.get_weights())
    batch = fixed_batch()
    assert float(plain.td_loss(batch)) != float(double.td_loss(batch))
    double.target_network.set_weights(double.q_network.get_weights())  # one network: the two targets agree
    plain.target_network.set_weights(plain.q_network.get_weights())
    np.testing.assert_allclose(float(plain.td_loss(batch)), float(double.td_loss(batch)), rtol=1e-6)


def make_agent(**overrides) -> DQN:
    return DQN(4, 2, Config(**overrides))


def fixed_batch(size: int = 32) -> Batch:
    rng = np.random.default_rng(0)
    return Batch(
        states=rng.normal(size=(size, 4)).astype(np.float32),
        actions=rng.integers(2, size=size).astype(np.int32),
        next_states=rng.normal(size=(size, 4)).astype(np.float32),
        rewards=np.ones(size, np.float32),
        terminated=(rng.random(size) < 0.2).astype(np.float32),
    )


def repeat(batch: Batch, times: int) -> Batch:
    return Batch(*(np.stack([field] * times) for field in batch))


def test_the_update_lowers_the_td_loss_on_a_fixed_batch():
    agent = make_agent(target_tau=0.0, steps_per_execution=5)  # tau 0: a frozen target
    batch = fixed_batch()
    before = float(agent.td_loss(batch))
    for _ in range(4):
        agent.learn(repeat(batch, 5))
    assert float(agent.td_loss(batch)) < 0.8 * before


def test_one_call_does_steps_per_execution_gradient_steps_and_reports_the_mean_max_q():
    agent = make_agent(steps_per_execution=3)
    batch = fixed_batch()
    loss, mean_q = agent.learn(repeat(batch, 3))
    assert int(agent.optimizer.iterations) == 3
    q = agent.q_network(batch.states).numpy()
    assert abs(mean_q - q.max(axis=1).mean()) < 1e-5 and loss > 0


def weights_equal(a, b) -> bool:
    return all(np.array_equal(x, y) for x, y in zip(a.get_weights(), b.get_weights(), strict=True))


def test_a_soft_update_moves_the_target_a_tau_sized_step_towards_the_online_network():
    agent = make_agent(target_tau=0.25, steps_per_execution=1)
    before = [w.copy() for w in agent.target_network.get_weights()]
    agent.learn(repeat(fixed_batch(), 1))
    for old, online, new in zip(before, agent.q_network.get_weights(), agent.target_network.get_weights()):
        np.testing.assert_allclose(new, 0.25 * online + 0.75 * old, rtol=1e-5, atol=1e-7)


def test_a_tau_of_one_copies_the_online_network_after_every_gradient_step():
    agent = make_agent(target_tau=1.0, steps_per_execution=3)
    agent.learn(repeat(fixed_batch(), 3))
    assert weights_equal(agent.q_network, agent.target_network)


def test_no_gradient_flows_into_the_target_network():
    agent = make_agent(target_tau=0.0, steps_per_execution=2)  # tau 0: only a gradient could move it
    before = [w.copy() for w in agent.target_network.get_weights()]
    agent.learn(repeat(fixed_batch(), 2))
    assert all(np.array_equal(w, v) for w, v in zip(agent.target_network.get_weights(), before))
    assert not all(np.array_equal(w, v) for w, v in zip(agent.q_network.get_weights(), before))


def test_any_env_with_a_flat_box_and_discrete_actions_trains(tmp_path):
    config = Settings(env_id="Acrobot-v1", total_steps=4096, learning_starts=256, eval_every=10**6)
    log = train_and_save(config, tmp_path / "m", tmp_path / "p", progress=False)
    model = keras.models.load_model(log.last_checkpoint)
    assert model.input_shape == (None, 6) and model.output_shape == (None, 3)  # Acrobot: 6 numbers, 3 actions
    assert log.rows and log.rows[-1]["loss"] != ""


# Compiled code kept on disk: a process that finds it skips XLA's compile and learns exactly the same weights.
# DQN_XLA_CACHE is read when the module loads TensorFlow (on import), so each probe is a process of its own.
CACHE_PROBE = """
import hashlib, os, re
import numpy as np, dqn_cartpole as d
d.keras.utils.set_random_seed(0)
agent, rng = d.DQN(4, 2, d.Config(batch_size=8)), np.random.default_rng(0)
memory = d.ReplayMemory(100, seed=0)
for _ in range(100):
    memory.store(rng.normal(size=4), rng.integers(2), rng.normal(size=4), 1.0, rng.random() < 0.1)
for _ in range(5):
    agent.learn(memory.sample(8, 4))
folder = re.search(r"--tf_xla_persistent_cache_directory=(\\S+)", os.environ.get("TF_XLA_FLAGS", ""))
digest = hashlib.sha256(b"".join(w.tobytes() for w in agent.q_network.get_weights())).hexdigest()
print(folder[1] if folder else None, digest)
"""


def test_compiled_code_is_kept_on_disk_and_a_run_from_it_learns_the_same_weights(tmp_path):
    home = tmp_path / "home"

    def probe(cache: str) -> list[str]:
        env = {k: v for k, v in os.environ.items() if k != "TF_XLA_FLAGS"}  # this process's own cache flag
        env |= {"HOME": str(home), "PYTHONPATH": str(ROOT), "DQN_XLA_CACHE": cache}
        result = subprocess.run([sys.executable, "-c", CACHE_PROBE], env=env, capture_output=True, text=True)
        assert result.returncode == 0, result.stderr[-2000:]
        return result.stdout.split()

    cache = tmp_path / "xla"
    first = probe(str(cache))
    entries = sorted(cache.glob("*.pb"))
    assert first[0] == str(cache) and entries  # it compiled and wrote what it compiled
    stamps = [path.stat().st_mtime_ns for path in entries]
    again = probe(str(cache))
    assert again == first and [path.stat().st_mtime_ns for path in sorted(cache.glob("*.pb"))] == stamps  # read
    off = probe("off")
    assert off == ["None", first[1]] and not (home / ".cache" / "dqn_cartpole").exists()  # none kept, same weights
