"""The replay memory: a deque of transitions, eviction order, batch shapes and dtypes."""

import numpy as np
import pytest

from dqn_cartpole import ReplayMemory, Transition


def transition(i: int):
    """A transition whose every field encodes i, so a sampled row can be checked field by field."""
    return np.full(4, i, np.float32), i % 2, np.full(4, i + 0.5, np.float32), float(i), i % 3 == 0


def filled(capacity: int, count: int) -> ReplayMemory:
    memory = ReplayMemory(capacity, seed=0)
    for i in range(count):
        memory.store(*transition(i))
    return memory


def test_the_memory_is_a_deque_of_printable_transitions():
    memory = filled(10, 2)
    first = memory.transitions[0]
    assert isinstance(first, Transition)
    assert (first.action, first.reward, first.terminated) == (0, 0.0, True)
    assert type(first.action) is int and type(first.reward) is float and type(first.terminated) is bool
    assert "reward=0.0" in repr(first) and "terminated=True" in repr(first)


def test_a_full_memory_evicts_the_oldest_transition_first():
    memory = filled(3, 3)
    assert [t.reward for t in memory.transitions] == [0.0, 1.0, 2.0]
    memory.store(*transition(3))
    assert len(memory) == 3
    assert [t.reward for t in memory.transitions] == [1.0, 2.0, 3.0]
    memory.store(*transition(4))
    assert set(memory.sample(3, num_batches=20).rewards.ravel()) == {2.0, 3.0, 4.0}


def test_a_batch_has_one_stacked_array_per_field_with_fixed_dtypes():
    batch = filled(100, 50).sample(16)  # one mini-batch, still with the leading axis of num_batches
    assert batch.states.shape == batch.next_states.shape == (1, 16, 4)
    assert batch.actions.shape == batch.rewards.shape == batch.terminated.shape == (1, 16)
    assert batch.states.dtype == batch.next_states.dtype == np.float32
    assert batch.rewards.dtype == batch.terminated.dtype == np.float32
    assert batch.actions.dtype == np.int32


def test_each_sampled_row_keeps_the_fields_of_one_transition_together():
    batch = filled(100, 50).sample(32, num_batches=2)
    i = batch.rewards.astype(int)
    np.testing.assert_array_equal(batch.states, np.repeat(i[..., None], 4, axis=-1))
    np.testing.assert_array_equal(batch.next_states, batch.states + 0.5)
    np.testing.assert_array_equal(batch.actions, i % 2)
    np.testing.assert_array_equal(batch.terminated, (i % 3 == 0).astype(np.float32))


def test_a_mini_batch_never_repeats_a_transition_as_random_sample_does():
    batch = filled(40, 40).sample(40, num_batches=5)
    for rewards in batch.rewards:
        assert sorted(rewards.tolist()) == [float(i) for i in range(40)]


def test_many_batches_come_back_with_a_leading_axis():
    batch = filled(100, 50).sample(8, num_batches=5)
    assert batch.states.shape == (5, 8, 4)
    assert batch.actions.shape == (5, 8)


def test_sampling_more_than_is_stored_is_a_clear_error():
    with pytest.raises(ValueError, match="cannot sample 5 transitions from a memory holding 3"):
        filled(10, 3).sample(5)


def test_the_same_seed_samples_the_same_batch():
    a, b = filled(100, 50).sample(16), filled(100, 50).sample(16)
    np.testing.assert_array_equal(a.rewards, b.rewards)
