"""Deep Q-learning (DQN) on Gymnasium's CartPole-v1 with TensorFlow/Keras, in one file.

    python dqn_cartpole.py train                      # train, checkpoint, plot (seconds)
    python dqn_cartpole.py train --preset article     # the article's own hyperparameters
    python dqn_cartpole.py play models/cartpole_dqn.keras
    python dqn_cartpole.py play --random              # the random agent, for comparison

Read Part 1 after the notebook: the algorithm, in the notebook's order, runnable on its own as
`train(new_run(Config()))`; "New here" marks what the notebook did not show. Part 2 is
reference: evaluation, checkpoints, resume, the log and plot, play and the command line. The
plumbing block below the imports is reference too.
"""

from __future__ import annotations

import argparse
import ast
import contextlib
import csv
import dataclasses
import hashlib
import importlib.util
import inspect
import json
import math
import os
import re
import shlex
import signal
import sys
import time
import uuid
import zipfile
from collections import deque
from pathlib import Path
from typing import NamedTuple

import gymnasium as gym
import numpy as np
from tqdm.auto import tqdm  # the notebook widget in Jupyter, a text bar in a shell

# ======================================================================================
# Plumbing, not the algorithm: loading TensorFlow quietly, and compiling. Part 1 uses `compiled`.
# TensorFlow prints C++ notes to stderr as it loads, whatever TF_CPP_MIN_LOG_LEVEL says: stderr goes to /dev/null.
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
_stderr, _devnull = os.dup(2), os.open(os.devnull, os.O_WRONLY)
os.dup2(_devnull, 2)
try:
    import keras
    import tensorflow as tf
    from keras import layers
finally:
    os.dup2(_stderr, 2)
    for _fd in (_stderr, _devnull):
        os.close(_fd)
with contextlib.suppress(RuntimeError):  # fixed already where TensorFlow ran an op before this import
    tf.config.threading.set_intra_op_parallelism_threads(1)  # one thread per pool: the network is tiny,
    tf.config.threading.set_inter_op_parallelism_threads(1)  # and a run repeats bit for bit


def keep_compiled_code(folder: str | None) -> Path | None:
    """Keep XLA's compiled code on disk, so that only a machine's first run compiles (2-3 s of each command).

    TensorFlow's own persistent cache: an entry is written whole or not at all, and loaded only for the same
    compiled graph, so a run from it repeats bit for bit. DQN_XLA_CACHE=DIR puts it elsewhere, =off keeps nothing.
    Read when XLA first compiles, so it is set here, before any compiled call. Returns the folder, or None.
    """
    flags = os.environ.get("TF_XLA_FLAGS", "")
    if folder in ("off", "") or "tf_xla_persistent_cache_directory" in flags:
        return None
    cache_home = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    path = Path(folder) if folder else cache_home / "dqn_cartpole" / f"xla-tensorflow-{tf.__version__}"
    try:  # a folder that cannot be written would fail the first compiled call: compile every run instead
        path.mkdir(parents=True, exist_ok=True)
        probe = path / f".write-test-{os.getpid()}"
        probe.touch()
        probe.unlink()
    except OSError:
        return None
    os.environ["TF_XLA_FLAGS"] = f"{flags} --tf_xla_persistent_cache_directory={path}".strip()
    return path


XLA_CACHE = keep_compiled_code(os.environ.get("DQN_XLA_CACHE"))

CONCRETE_FUNCTIONS = True  # compiled's trick: a concrete function, called flat; tests/benchmark.py prints what it saves
# The signals that stop a run (Ctrl-C and SIGTERM; RunLog.stopping_on_signals handles them). One landing while the
# main thread runs oneDNN's matrix kernels can corrupt the heap (glibc then aborts: "corrupted size vs. prev_size"),
# so a compiled call holds them until it returns; Python's handler runs then.
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def compiled(function):
    """`function` compiled by XLA, called with NumPy arrays: in Part 1, read `compiled(f)` as `f`, only faster.

    A call into TensorFlow costs about a millisecond, more than a gradient step of this network: XLA fuses
    the small layers into a few kernels, and a concrete function skips tf.function's argument matching.
    The first call fixes each argument's dtype and number of axes (the axes' sizes may vary) and compiles.
    """
    signature = None

    def call(*arrays):
        nonlocal signature
        if signature is None:
            specs = [tf.TensorSpec([None] * np.ndim(a), np.asarray(a).dtype) for a in arrays]
            traced = tf.function(function, input_signature=specs, jit_compile=True)
            signature = specs, (flat_call(traced.get_concrete_function()) if CONCRETE_FUNCTIONS else traced)
        specs, run = signature
        tensors = [tf.constant(a, spec.dtype) for a, spec in zip(arrays, specs)]
        held = signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
        try:
            return run(*tensors)
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, held)

    return call


def flat_call(concrete):
    """Call a concrete function with its tensors as they are: its public call first binds them to the traced
    signature again, about 100 us of Python per call (a third of a greedy call). `_call_flat` is TensorFlow's own
    entry point behind that call (private, unchanged since TensorFlow 2.2); where it is missing, the public call."""
    if not hasattr(concrete, "_call_flat"):
        return concrete
    return lambda *tensors: concrete._call_flat(list(tensors), concrete.captured_inputs)


# ======================================================================================
# Part 1: the algorithm, piece by piece; each heading names the notebook section that explains it.


# Configuration: every hyperparameter, described by the string under it, and each also a flag (--target-tau for
# target_tau); the notebook's §14 sets them beside the article's.
# New here: not shown in the notebook.
@dataclasses.dataclass
class Config:
    env_id: str = "CartPole-v1"
    """Gymnasium environment id (needs a 1-D Box observation and Discrete actions)."""
    seed: int = 0
    """One seed from which every random stream of the run is derived."""
    episodes: int = 1000
    """Stop after exactly this many training episodes (of several ending in the last step, the extra are dropped)."""
    total_steps: int = 100_000
    """Stop after this many environment steps over all parallel environments (rounded up to a multiple of num_envs)."""
    num_envs: int = 8
    """Environments stepped side by side, so one network call picks every env's action."""
    hidden_units: tuple[int, ...] = (128, 128)
    """Width of each hidden Dense(relu) layer of the Q-network; none at all makes Q linear in the state."""
    learning_rate: float = 1e-3
    """Adam's learning rate (the article's: 0.01)."""
    gamma: float = 0.99
    """Discount factor of future rewards (the article's: 0.95)."""
    double_dqn: bool = True
    """Double DQN: the online network picks the next action, the target network scores it."""
    memory_size: int = 10_000
    """Replay memory capacity; once full, each new transition evicts the oldest."""
    batch_size: int = 128
    """Transitions per gradient step (the article's: 16)."""
    learning_starts: int = 1000
    """Transitions to collect before the first gradient step (the article's: 160)."""
    train_every: int = 16
    """Environment steps between two calls of the compiled update (a multiple of num_envs)."""
    steps_per_execution: int = 8
    """Gradient steps in each compiled call (named as in Keras): 8 every 16 env steps is one per 2 env steps."""
    target_tau: float = 0.02
    """After each gradient step, target = tau * online + (1 - tau) * target: 1.0 copies the online network."""
    loss: str = "huber"
    """TD loss: 'huber' or 'mse'."""
    max_grad_norm: float = 1.0
    """Rescale the gradients together so that their global norm is at most this (inf: never)."""
    epsilon_schedule: str = "linear"
    """'linear': epsilon_start to epsilon_end over env steps; 'episode': x epsilon_decay per episode."""
    epsilon_start: float = 1.0
    """Exploration rate at the start of training (the article's: 0.4)."""
    epsilon_end: float = 0.05
    """Lowest exploration rate (the article's: 0.1)."""
    epsilon_decay_steps: int = 3000
    """Env steps the linear schedule takes from epsilon_start to epsilon_end."""
    epsilon_decay: float = 0.95
    """Factor applied to epsilon after every episode by the 'episode' schedule."""


# The Q-network (notebook §3): a state in, one Q-value per action out, so a single forward pass scores
# every action (the architecture of the Atari DQN paper).
def build_q_network(obs_dim: int, n_actions: int, hidden_units=(128, 128)) -> keras.Model:
    """An MLP from an observation to a linear Q-value for each action (hidden_units=(): Q linear in the state)."""
    inputs = keras.Input(shape=(obs_dim,), name="state")
    x = inputs
    for i, units in enumerate(hidden_units):
        x = layers.Dense(units, activation="relu", name=f"hidden_{i}")(x)
    return keras.Model(inputs, layers.Dense(n_actions, name="q_values")(x), name="q_network")


def greedy_policy(q_network: keras.Model):
    """A function from a batch of states to argmax_a Q(s, a) for each, one compiled call per batch."""
    greedy = compiled(lambda states: tf.argmax(q_network(states), axis=-1, output_type=tf.int32))
    return lambda states: greedy(states).numpy()


# The environments (notebook §4, in full §10): num_envs copies stepped side by side by Gymnasium's vector API.
def make_envs(env_id: str, num_envs: int, max_steps: int | None = None) -> gym.vector.VectorEnv:
    """Vectorised envs with same-step autoreset, recording each episode's return and length; max_steps: a time limit."""
    # Same-step autoreset: the step that ends an episode returns the next one's first observation and puts the
    # last in info["final_obs"]. (The default, next-step autoreset, would join two episodes in one transition.)
    envs = gym.make_vec(env_id, num_envs, vectorization_mode="sync", max_episode_steps=max_steps,
                        vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP})  # fmt: skip
    return gym.wrappers.vector.RecordEpisodeStatistics(envs)


def final_observations(next_states: np.ndarray, info: dict) -> np.ndarray:
    """Where an episode just ended, swap the reset observation back for the true last one."""
    final, ended = next_states.copy(), info.get("_final_obs", [])  # "_final_obs": which envs' episodes ended
    for i in np.flatnonzero(ended):
        final[i] = info["final_obs"][i]
    return final


# Experience replay (notebook §5): a bounded memory of transitions, sampled in random mini-batches.
# Training on random old transitions rather than the last few breaks the correlation between
# consecutive steps that makes Q-learning with a network unstable.
class Transition(NamedTuple):
    state: np.ndarray
    action: int
    next_state: np.ndarray
    reward: float
    terminated: bool  # the article's `done`: a real end (the pole fell or the cart left the track), not a time limit


class Batch(NamedTuple):  # transitions by field: sample stacks (num_batches, batch_size, ...); td_loss takes one
    states: np.ndarray
    actions: np.ndarray
    next_states: np.ndarray
    rewards: np.ndarray
    terminated: np.ndarray


class ReplayMemory:
    """The last `capacity` transitions, in a collections.deque that evicts the oldest."""

    def __init__(self, capacity: int, seed=None):
        self.transitions: deque[Transition] = deque(maxlen=capacity)
        self.rng = np.random.default_rng(seed)

    def __len__(self) -> int:
        return len(self.transitions)

    def store(self, state, action, next_state, reward, terminated) -> None:
        state, next_state = np.asarray(state, np.float32), np.asarray(next_state, np.float32)
        self.transitions.append(Transition(state, int(action), next_state, float(reward), bool(terminated)))

    def sample(self, batch_size: int, num_batches: int = 1) -> Batch:
        """`num_batches` mini-batches of distinct transitions each (as random.sample draws), stacked."""
        if batch_size > len(self):
            raise ValueError(f"cannot sample {batch_size} transitions from a memory holding {len(self)}.")
        picks = np.concatenate([self.rng.choice(len(self), batch_size, replace=False) for _ in range(num_batches)])
        picked = (self.transitions[i] for i in picks)
        states, actions, next_states, rewards, terminated = zip(*picked)  # five tuples, one per field
        shape = (num_batches, batch_size)  # and a last axis of 4 for the states: -1 below
        return Batch(
            states=np.array(states).reshape(*shape, -1),
            actions=np.array(actions, np.int32).reshape(shape),
            next_states=np.array(next_states).reshape(*shape, -1),
            rewards=np.array(rewards, np.float32).reshape(shape),
            terminated=np.array(terminated, np.float32).reshape(shape),
        )


# The TD target (notebook §6): regress Q(s, a) towards r + gamma * Q_target(s', a'), a' a network's best next action.
def td_targets(rewards, terminated, next_q_target, gamma: float, next_q_online=None):
    """r + gamma * Q_target(s', a'), the bootstrap term dropped only where s' is terminal (a time limit is not).

    Plain DQN picks a' = argmax Q_target(s', .); given `next_q_online`, Double DQN picks it by the online network.
    """
    chooser = next_q_target if next_q_online is None else next_q_online
    next_actions = tf.argmax(chooser, axis=-1, output_type=tf.int32)
    next_values = tf.gather(next_q_target, next_actions, batch_dims=1)  # row i: next_q_target[i, next_actions[i]]
    return rewards + gamma * next_values * (1.0 - terminated)


# The update (notebook §7): the loss, a gradient step, the target network's update; K steps per call (§11).
class DQN:
    """The online Q-network, its target network, the optimiser and the compiled update."""

    def __init__(self, obs_dim: int, n_actions: int, config: Config):
        self.config, self.n_actions = config, n_actions
        self.q_network = build_q_network(obs_dim, n_actions, config.hidden_units)
        self.target_network = build_q_network(obs_dim, n_actions, config.hidden_units)
        self.target_network.set_weights(self.q_network.get_weights())
        self.tau = tf.Variable(config.target_tau, trainable=False)  # a variable: can be changed after compiling
        clip = None if math.isinf(config.max_grad_norm) else config.max_grad_norm
        self.optimizer = keras.optimizers.Adam(config.learning_rate, global_clipnorm=clip)
        # Adam keeps two running averages per weight: build makes them now, as compiled code may not.
        self.optimizer.build(self.q_network.trainable_variables)
        self.loss_fn = keras.losses.Huber() if config.loss == "huber" else keras.losses.MeanSquaredError()
        self._learn = compiled(self._gradient_steps)  # the update, compiled
        self.greedy_actions = greedy_policy(self.q_network)  # argmax_a Q(s, a) for a batch of states

    def td_loss(self, batch: Batch):
        """The loss between Q(s, a) of the actions taken and their TD targets."""
        next_q = self.target_network(batch.next_states)
        next_q_online = self.q_network(batch.next_states) if self.config.double_dqn else None
        targets = td_targets(batch.rewards, batch.terminated, next_q, self.config.gamma, next_q_online)
        targets = tf.stop_gradient(targets)  # a fixed label, as in supervised learning: no gradient flows into it
        # Row i's Q-value of the action it took, q[i, actions[i]], is the one regressed: the article got
        # nearly the same by overwriting that entry of predict's output with the target and fitting them all.
        q_taken = tf.gather(self.q_network(batch.states), batch.actions, batch_dims=1)
        return self.loss_fn(targets, q_taken)

    def gradient_step(self, batch: Batch):
        with tf.GradientTape() as tape:
            loss = self.td_loss(batch)
        gradients = tape.gradient(loss, self.q_network.trainable_variables)
        self.optimizer.apply(gradients, self.q_network.trainable_variables)
        self.update_target()
        return loss

    def update_target(self):
        # Polyak averaging: target = tau * online + (1 - tau) * target, weight by weight (tau 1: a copy).
        for target, online in zip(self.target_network.weights, self.q_network.weights):
            target.assign(self.tau * online + (1.0 - self.tau) * target)

    def _gradient_steps(self, states, actions, next_states, rewards, terminated):
        """A gradient step for each of K mini-batches, stacked: every argument has a leading axis of K."""
        steps, total_loss = tf.shape(rewards)[0], tf.constant(0.0)
        for k in tf.range(steps):  # compiled as one loop in the graph: read it as a Python for
            total_loss += self.gradient_step(Batch(states[k], actions[k], next_states[k], rewards[k], terminated[k]))
        mean_q = tf.reduce_mean(tf.reduce_max(self.q_network(states[-1]), axis=-1))
        return total_loss / tf.cast(steps, tf.float32), mean_q

    def learn(self, stacked: Batch) -> tuple[float, float]:
        """One compiled call: a gradient step per mini-batch. Returns the mean TD loss and the last one's mean max Q."""
        loss, mean_q = self._learn(*stacked)  # Batch's five fields: the five arguments above
        return float(loss), float(mean_q)


# Exploration (notebook §8): epsilon-greedy, with epsilon falling as training goes on.
def epsilon_at(config: Config, env_steps: int, episodes: int) -> float:
    """The exploration rate after `env_steps` env steps and `episodes` finished episodes."""
    if config.epsilon_schedule == "episode":  # the article's: a factor per finished episode
        return max(config.epsilon_end, config.epsilon_start * config.epsilon_decay**episodes)
    fraction = min(1.0, env_steps / config.epsilon_decay_steps)
    return (1.0 - fraction) * config.epsilon_start + fraction * config.epsilon_end


def select_actions(agent: DQN, states: np.ndarray, epsilon: float, rng: np.random.Generator) -> np.ndarray:
    """A random action with probability epsilon, else the greedy one; one per env."""
    explore = rng.random(len(states)) < epsilon
    random_actions = rng.integers(agent.n_actions, size=len(states))
    if explore.all():  # no network call while every env explores
        return random_actions
    return np.where(explore, random_actions, agent.greedy_actions(states))


# The training loop (notebook §9; its seeds and its stop: §12).
@dataclasses.dataclass
class Run:
    """Everything the next training step depends on: saving it all is what lets a run resume exactly."""

    config: Config
    envs: gym.vector.VectorEnv
    agent: DQN
    memory: ReplayMemory
    rng: np.random.Generator  # exploration draws
    states: np.ndarray  # each env's current observation
    env_steps: int = 0
    episodes: int = 0
    loss: float = math.nan  # of the last update
    mean_q: float = math.nan


def new_run(config: Config) -> Run:
    """Envs, agent, memory and random streams of a fresh run: independent streams from one seed."""
    # spawn(4): four child seeds whose random streams do not overlap; generate_state(n): n integers from one.
    network, replay, exploration, env_starts = np.random.SeedSequence(config.seed).spawn(4)
    keras.utils.set_random_seed(int(network.generate_state(1)[0]))  # seeds Keras: the networks' first weights
    envs = make_envs(config.env_id, config.num_envs)
    agent = DQN(envs.single_observation_space.shape[0], int(envs.single_action_space.n), config)
    states, _ = envs.reset(seed=env_starts.generate_state(config.num_envs).tolist())  # one seed per env
    memory = ReplayMemory(config.memory_size, seed=replay)
    return Run(config, envs, agent, memory, np.random.default_rng(exploration), states)


class Bookkeeping:
    """Where the loop hands finished episodes. This one keeps their returns; a subclass may evaluate, save, stop."""

    stop = False  # set to end training after the current step

    def __init__(self):
        self.returns: list[float] = []

    def episodes_finished(self, run: Run, returns: np.ndarray, lengths: np.ndarray, epsilon: float) -> None:
        self.returns.extend(returns.tolist())


def train(run: Run, bookkeeping: Bookkeeping | None = None) -> Bookkeeping:
    """Act, step the envs, store, learn; hand each step's finished episodes to the bookkeeping."""
    config, bookkeeping = run.config, bookkeeping or Bookkeeping()
    while run.env_steps < config.total_steps and run.episodes < config.episodes and not bookkeeping.stop:
        epsilon = epsilon_at(config, run.env_steps, run.episodes)
        actions = select_actions(run.agent, run.states, epsilon, run.rng)
        next_states, rewards, terminated, truncated, info = run.envs.step(actions)
        # Store `terminated`, not `terminated or truncated`: see td_targets.
        for transition in zip(run.states, actions, final_observations(next_states, info), rewards, terminated):
            run.memory.store(*transition)
        run.states = next_states  # where an episode ended, already the next episode's first observation
        run.env_steps += config.num_envs
        # Learn once per train_every env steps (a multiple of num_envs: 16 = every second step of the 8 envs).
        if len(run.memory) >= config.learning_starts and run.env_steps % config.train_every == 0:
            run.loss, run.mean_q = run.agent.learn(run.memory.sample(config.batch_size, config.steps_per_execution))
        # The envs whose episode ended, either way; none past config.episodes (3 to go and 5 ended: the first 3).
        ended = np.flatnonzero(terminated | truncated)[: config.episodes - run.episodes]
        if len(ended):
            run.episodes += len(ended)
            stats = info["episode"]  # from RecordEpisodeStatistics: each episode's return "r" and length "l"
            bookkeeping.episodes_finished(run, stats["r"][ended], stats["l"][ended], epsilon)
    return bookkeeping


# ======================================================================================
# Part 2: around the algorithm, in this order:
#   settings and presets (Settings, ARTICLE, check_settings); evaluation (make_single_env, env_seeds,
#   run_episodes); the bookkeeping (RunLog: CSV rows, screen and check, best.keras, checkpoints,
#   tqdm, TensorBoard, Ctrl-C) and train_and_save; saving and exact resume (save_checkpoint,
#   restore); the log and plot; play and GIF; the command line (main).
# --------------------------------------------------------------------------------------
# Settings of a run, and the article's preset
# --------------------------------------------------------------------------------------
@dataclasses.dataclass
class Settings(Config):
    """The algorithm's Config plus how a run is evaluated, stopped and checkpointed."""

    eval_every: int = 1000
    """Env steps between greedy evaluations (run when an episode ends)."""
    eval_episodes: int = 10
    """Greedy episodes of each evaluation: a cheap, noisy screen."""
    confirm_episodes: int = 100
    """Greedy episodes of the check that follows a screen at the reward threshold, on other seeds."""
    early_stop: bool = True
    """Stop once a check passes; with --no-early-stop, train on with the solved_* step sizes."""
    solved_learning_rate: float = 3e-4
    """With --no-early-stop: the learning rate from the first passed check on."""
    solved_target_tau: float = 0.005
    """With --no-early-stop: target_tau from the first passed check on."""
    checkpoint_every: int = 25
    """Save models/RUN/episode_NNNN.keras each time the episode count passes a multiple of this."""


# The article's settings, every one written out: 1000 episodes, one environment, four Dense(16)
# layers, MSE, Adam at 0.01, gamma 0.95, a memory of 10,000 sampled 16 at a time from 160 on, a
# gradient step after every env step, epsilon 0.4 x0.95 per episode down to 0.1, and no target
# network (a hard copy after every step is the same as regressing on the network itself). Ours stop
# at the first passed check; `--preset article --no-early-stop` runs all 1000 episodes as it did.
ARTICLE = Settings(
    episodes=1000, total_steps=1_000_000, num_envs=1, hidden_units=(16, 16, 16, 16), learning_rate=0.01,
    gamma=0.95, double_dqn=False, memory_size=10_000, batch_size=16, learning_starts=160, train_every=1,
    steps_per_execution=1, target_tau=1.0, loss="mse", max_grad_norm=math.inf,
    epsilon_schedule="episode", epsilon_start=0.4, epsilon_decay=0.95, epsilon_end=0.1, solved_learning_rate=0.01,
    solved_target_tau=1.0, checkpoint_every=10,
)  # fmt: skip
PRESETS = {"default": Settings(), "article": ARTICLE}


def check_settings(config: Settings) -> None:
    """Raise ValueError, with one sentence, for a setting that cannot work."""
    positive = ("episodes total_steps num_envs memory_size batch_size train_every steps_per_execution "
                "epsilon_decay_steps eval_every eval_episodes confirm_episodes "
                "checkpoint_every")  # fmt: skip
    for name in positive.split():
        if getattr(config, name) <= 0:
            raise ValueError(f"{name} must be a positive whole number, got {getattr(config, name)}.")
    if config.seed < 0:
        raise ValueError(f"seed must be a whole number of at least 0, got {config.seed}: change --seed.")
    if any(units <= 0 for units in config.hidden_units):
        raise ValueError(f"hidden_units must be positive widths (or none, for a linear Q), got {config.hidden_units}.")
    for name in ("epsilon_start", "epsilon_end", "epsilon_decay"):
        if not 0.0 <= getattr(config, name) <= 1.0:
            raise ValueError(f"{name} must lie in [0, 1], got {getattr(config, name)}.")
    if not 0.0 <= config.gamma < 1.0:
        raise ValueError(f"gamma must lie in [0, 1), got {config.gamma}.")
    for name in ("target_tau", "solved_target_tau"):
        if not 0.0 < getattr(config, name) <= 1.0:
            raise ValueError(f"{name} must lie in (0, 1], got {getattr(config, name)}.")
    for name in ("learning_rate", "solved_learning_rate", "max_grad_norm"):
        if not getattr(config, name) > 0:
            raise ValueError(f"{name} must be positive, got {getattr(config, name)}.")
    if config.batch_size > min(config.memory_size, config.learning_starts):
        raise ValueError(f"batch_size ({config.batch_size}) cannot exceed memory_size or learning_starts: "
                         "lower --batch-size or raise --learning-starts.")  # fmt: skip
    if config.learning_starts > config.memory_size:
        raise ValueError(f"learning_starts ({config.learning_starts}) cannot exceed memory_size "
                         f"({config.memory_size}): raise --memory-size or lower --learning-starts.")  # fmt: skip
    if config.train_every % config.num_envs:
        raise ValueError(f"train_every ({config.train_every}) must be a multiple of num_envs ({config.num_envs}), "
                         "as all envs step together: change --train-every too.")  # fmt: skip
    if config.loss not in ("huber", "mse"):
        raise ValueError(f"loss must be 'huber' or 'mse', got {config.loss!r}.")
    if config.epsilon_schedule not in ("linear", "episode"):
        raise ValueError(f"epsilon_schedule must be 'linear' or 'episode', got {config.epsilon_schedule!r}.")
    make_single_env(config.env_id).close()  # an env this DQN cannot drive is refused here


BOX2D_INSTALL = "pip install box2d==2.3.10"  # the wheel Gymnasium 1.4's box2d extra pins, for Python 3.11-3.13


def make_single_env(env_id: str, render_mode: str | None = None, max_steps: int | None = None) -> gym.Env:
    """One Gymnasium env for evaluation and play, refusing any that this DQN cannot drive."""
    if render_mode == "rgb_array":
        os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # draw off-screen: no display needed
    if render_mode == "human":  # a window without OpenGL: Mesa's OpenGL brings an LLVM that crashes into TensorFlow's
        os.environ.setdefault("SDL_FRAMEBUFFER_ACCELERATION", "0")
    try:
        env = gym.make(env_id, render_mode=render_mode, max_episode_steps=max_steps)
    except gym.error.DependencyNotInstalled as error:  # Box2D, for LunarLander: optional, not in requirements.txt
        if "box2d" in str(gym.spec(env_id).entry_point):
            raise ValueError(f"{env_id} needs Box2D, which the tutorial does not install: {BOX2D_INSTALL}") from None
        raise ValueError(f"{env_id} needs a package that is not installed ({error}).") from None
    except gym.error.Error as error:
        raise ValueError(f"unknown environment id {env_id!r} ({error}).") from None
    obs_space, action_space = env.observation_space, env.action_space
    if not (isinstance(obs_space, gym.spaces.Box) and len(obs_space.shape) == 1):
        env.close()
        raise ValueError(f"{env_id} has observations {obs_space}; this DQN needs a 1-D Box.")
    if not isinstance(action_space, gym.spaces.Discrete):
        env.close()
        raise ValueError(f"{env_id} has actions {action_space}; this DQN needs Discrete actions.")
    return env


# --------------------------------------------------------------------------------------
# Evaluation: greedy episodes on env seeds of their own
# --------------------------------------------------------------------------------------
# Env seeds. Training starts its envs from seeds below 2**32 (new_run); the screen, the
# check and `play` each draw theirs from a block of their own above it, so no two of them
# ever start an episode from the same seed, for any run seed.
SEED_BLOCKS = {"screen": 1, "check": 2, "play": 3}  # block b holds the seeds [b * 2**32, (b + 1) * 2**32)
PLAY_SEED = SEED_BLOCKS["play"] * 2**32


def env_seeds(seed: int, use: str, count: int) -> list[int]:
    """`count` consecutive env seeds of run `seed` for one use, all inside that use's block."""
    start = int(np.random.SeedSequence([seed, SEED_BLOCKS[use]]).generate_state(1)[0]) % (2**32 - count)
    return [SEED_BLOCKS[use] * 2**32 + start + i for i in range(count)]


def run_episodes(policy, envs: list[gym.Env], seeds: list[int], frames: list | None = None) -> list[float]:
    """Play one episode in each env, side by side, with `policy` (a batch of states -> actions).

    Returns the episode returns. With `frames`, envs[0] (made with render_mode="rgb_array")
    is rendered after every step and its frames appended to the list. Without, where Gymnasium
    has a NumPy vector env of the kind (CartPole), it steps every episode at once (see vector_twin).
    """
    states = np.stack([env.reset(seed=seed)[0] for env, seed in zip(envs, seeds)]).astype(np.float32)
    returns = np.zeros(len(envs))
    running = np.ones(len(envs), dtype=bool)
    twin = vector_twin(envs) if frames is None else None
    if frames is not None:
        frames.append(envs[0].render())
    while running.any():
        actions = policy(states)
        if twin is not None:  # one step of all the episodes; those already ended step on, unseen
            states, rewards, terminated, truncated, _ = twin.step(actions)
            returns += rewards * running
            running &= ~(terminated | truncated)
            continue
        for i in np.flatnonzero(running):
            state, reward, terminated, truncated, _ = envs[i].step(int(actions[i]))
            states[i] = state
            returns[i] += reward
            running[i] = not (terminated or truncated)
            if frames is not None and i == 0:
                frames.append(envs[0].render())
    if twin is not None:
        twin.close()
    return returns.tolist()


def vector_twin(envs: list[gym.Env]) -> gym.vector.VectorEnv | None:
    """Gymnasium's own vector env of these envs' kind, its episodes starting where theirs now are; None if it has none.

    Stepping a list of envs costs Python per env and step: a NumPy vector env steps them all at once. It can start
    from the single envs' states where both keep the physics in `.state` (CartPole: one column per env), and then
    steps exactly as they would, bit for bit (tests/test_envs.py compares them).
    """
    spec, cores = envs[0].spec, [env.unwrapped for env in envs]
    if spec is None or spec.vector_entry_point is None or any(env.render_mode is not None for env in envs):
        return None
    if not all(isinstance(getattr(core, "state", None), np.ndarray) for core in cores):
        return None
    twin = gym.make_vec(spec.id, len(envs), vectorization_mode="vector_entry_point",
                        max_episode_steps=spec.max_episode_steps)  # fmt: skip
    twin.reset(seed=0)  # then the state of every env is overwritten
    starts = np.stack([core.state for core in cores], axis=1)
    if getattr(twin.unwrapped, "state", None) is None or np.shape(twin.unwrapped.state) != starts.shape:
        twin.close()
        return None
    twin.unwrapped.state = starts
    return twin


def random_policy(n_actions: int, seed: int):
    rng = np.random.default_rng(seed)
    return lambda states: rng.integers(n_actions, size=len(states))


# --------------------------------------------------------------------------------------
# The bookkeeping of a run: one row per episode, evaluations, the best and periodic
# checkpoints, the progress bar, TensorBoard, Ctrl-C.
# --------------------------------------------------------------------------------------
LOG_FIELDS = ["episode", "env_steps", "return", "length", "epsilon", "loss", "mean_q", "eval_return",
              "check_return", "wall_seconds"]  # fmt: skip


# Where a run's files go. Every run has a folder of its own in models/ and one of the same name in plots/,
# numbered as the SB3 zoo numbers its runs: CartPole-v1_1, CartPole-v1_2, ... (`--name` sets the part before
# the number). models/NAME holds the checkpoints and best.keras; plots/NAME the CSV, the plot and the
# TensorBoard events. Both hold run.json: the run's id and the settings it started with. Every checkpoint's
# state records the id and the plots folder, so a resume finds the run again, and a train never writes into
# a folder that another run claimed: nothing a run wrote is ever deleted or overwritten by another.
@dataclasses.dataclass
class RunPaths:
    models_dir: Path
    plots_dir: Path
    run_id: str  # the same in both run.json files and every state file of the run

    @property
    def name(self) -> str:
        return self.models_dir.name

    def checkpoint(self, episode: int) -> Path:
        return self.models_dir / f"episode_{episode:04d}.keras"

    @property
    def best(self) -> Path:
        return self.models_dir / "best.keras"

    @property
    def log(self) -> Path:
        return self.plots_dir / "training_log.csv"

    @property
    def plot(self) -> Path:
        return self.plots_dir / "rewards.png"

    def record(self, tensorboard: bool) -> dict:
        """What a state file records of its run: the id, and its other folder relative to the checkpoints."""
        return {"id": self.run_id, "name": self.name, "plots": os.path.relpath(self.plots_dir, self.models_dir),
                "tensorboard": tensorboard}  # fmt: skip

    def claim(self, config: Settings, resumed_from: Path | None) -> None:
        """Write run.json into both (new, empty) folders."""
        info = {"run": self.name, "id": self.run_id, "started": time.strftime("%Y-%m-%d %H:%M:%S"),
                "resumed_from": resumed_from and str(resumed_from), "settings": dataclasses.asdict(config)}  # fmt: skip
        for folder in (self.models_dir, self.plots_dir):
            atomic_write(folder / "run.json", lambda tmp: Path(tmp).write_text(json.dumps(info, indent=1) + "\n"))


def run_id_in(folder: Path) -> str | None:
    """The id in a folder's run.json, or None."""
    try:
        return json.loads((folder / "run.json").read_text())["id"]
    except (OSError, ValueError, KeyError, TypeError):
        return None


def new_run_paths(models_root, plots_root, prefix: str, config: Settings, resumed_from: Path | None = None) -> RunPaths:
    """Claim the next free PREFIX_N in both roots, a run of its own whatever else is there, and write its run.json."""
    roots, pattern = [Path(models_root), Path(plots_root)], re.compile(re.escape(prefix) + r"_(\d+)")
    taken = [
        int(m[1]) for root in roots if root.is_dir() for path in root.iterdir() if (m := pattern.fullmatch(path.name))
    ]
    number = max(taken, default=0) + 1
    while True:
        made = []
        try:
            for root in dict.fromkeys(roots):  # once, where both roots are one folder
                (root / f"{prefix}_{number}").mkdir(parents=True)  # fails if it exists: a run beside this one took N
                made.append(root / f"{prefix}_{number}")
            break
        except OSError as error:
            for folder in made:
                folder.rmdir()  # empty: made just now
            if not isinstance(error, FileExistsError):
                raise ValueError(f"cannot write to folder {root} ({error.strerror}).") from None
            number += 1
    paths = RunPaths(roots[0] / f"{prefix}_{number}", roots[1] / f"{prefix}_{number}", uuid.uuid4().hex)
    paths.claim(config, resumed_from)
    return paths


def run_paths(config: Settings, models_root, plots_root, prefix: str | None, checkpoint: Path | None = None,
              record: dict | None = None) -> tuple[RunPaths, str | None]:  # fmt: skip
    """Where a run writes: a new run's folders, claimed; or, resuming its latest checkpoint, a run's own."""
    if record is None:
        return new_run_paths(models_root or "models", plots_root or "plots", prefix or config.env_id, config), None
    saved = record["run"]
    own = RunPaths(checkpoint.parent, Path(os.path.normpath(checkpoint.parent / saved["plots"])), saved["id"])
    last = max(own.models_dir.glob("episode_*.keras"), key=saved_env_steps, default=checkpoint)  # where it left off
    at_home = run_id_in(own.models_dir) == own.run_id  # in its run's folder, not copied away from it
    home = (own.models_dir.parent, own.plots_dir.parent) if at_home else (Path("models"), Path("plots"))
    roots = (Path(models_root or home[0]), Path(plots_root or home[1]))
    asked = bool(prefix) or roots != home  # a new run there
    reasons = {  # for a new run, the first that applies
        f"{checkpoint.parent} is not the folder of the run that saved {checkpoint.name}": not at_home,
        f"{checkpoint.name} is not where {own.name} left off": checkpoint.name == own.best.name,
        f"{own.name} went on past {checkpoint.name} ({last.name})": saved_env_steps(last) > record["env_steps"],
    }
    why = next((reason for reason, applies in reasons.items() if applies), None)
    if not asked and why is None:  # the run's latest checkpoint: the run goes on
        if run_id_in(own.plots_dir) not in (None, own.run_id):
            raise ValueError(f"{own.plots_dir} holds another run's files (its run.json): move them, or resume into "
                             "a new run with --name NAME.")  # fmt: skip
        own.plots_dir.mkdir(parents=True, exist_ok=True)
        return own, f"resuming {own.name} at {checkpoint.name}"
    paths = new_run_paths(*roots, prefix or saved["name"].rpartition("_")[0] or config.env_id, config, checkpoint)
    reason = "as asked," if asked else f"{why}, so"
    return paths, f"note: {reason} this resume is a new run, {paths.name} ({own.name} stays as it is)"


class RunLog(Bookkeeping):
    """Part 2's bookkeeping: what happens each time the training loop hands over finished episodes."""

    def __init__(self, config: Settings, paths: RunPaths, progress: bool = True, tensorboard: bool = False):
        super().__init__()
        self.config, self.paths, self.tensorboard = config, paths, tensorboard
        self.threshold = gym.spec(config.env_id).reward_threshold  # 475 for CartPole-v1
        self.rows: list[dict] = []  # one per episode
        self.final_rows: list[dict] = []  # an evaluation at a budget's end, after the last episode: in the CSV only
        self.checkpoints: list[int] = []  # episodes with a checkpoint, for the plot
        self.best_eval, self.best_check, self.best_episode = -math.inf, -math.inf, None
        self.passed_check = False
        self.screen_step: int | None = None  # the first screen at the threshold
        self.solved_step: int | None = None  # the first passed check
        self.next_eval = config.eval_every
        self.last_eval_step: int | None = None  # the env step of the last evaluation
        self.best_digest: str | None = None  # weights_digest of the network in best.keras
        self.best_weights: list[np.ndarray] = []  # that network's weights: every state holds them (restore_best)
        self.best_due = False  # best.keras is saved at the end of the step, with the step's bookkeeping done
        self.signal: int | None = None  # the signal that stopped training, if any
        self.loop_over = False  # once the training loop has returned, a signal changes nothing: the saves finish
        self.resumed_from: Path | None = None  # the checkpoint this run resumed from, never overwritten
        self.last_checkpoint: Path | None = None  # written by finish()
        self.started = time.perf_counter()
        # The screen and the check play fixed seeds of their own: a check never replays the screen.
        self.screen = (env_seeds(config.seed, "screen", config.eval_episodes), [])
        self.check = (env_seeds(config.seed, "check", config.confirm_episodes), [])
        # The bar counts the budget that ends the run: episodes if that many full-length ones fit in total_steps.
        limit = gym.spec(config.env_id).max_episode_steps
        self.in_steps = not (limit and config.episodes * limit <= config.total_steps)
        total = last_step(config) if self.in_steps else config.episodes
        self.bar = tqdm(total=total, disable=not progress, unit="step" if self.in_steps else "ep", dynamic_ncols=True)
        self.writer = tf.summary.create_file_writer(str(paths.plots_dir)) if tensorboard else None

    SAVED = ("rows", "checkpoints", "best_eval", "best_check", "best_episode", "passed_check", "screen_step",
             "solved_step", "next_eval", "last_eval_step", "best_digest", "final_rows")  # fmt: skip

    def state(self) -> dict:
        """What resuming needs to carry the log on (JSON)."""
        return {name: getattr(self, name) for name in self.SAVED} | {"wall_seconds": self.seconds()}

    def load(self, state: dict, run: Run) -> None:
        for name in self.SAVED:
            setattr(self, name, state[name])
        self.started = time.perf_counter() - state["wall_seconds"]
        self.advance(run, resumed=True)
        if self.passed_check:  # resuming a run that had passed: it goes on with the smaller steps (the state wins)
            self.slow_down(run)

    def seconds(self) -> float:
        return time.perf_counter() - self.started

    def advance(self, run: Run, resumed: bool = False) -> None:
        self.bar.update((run.env_steps if self.in_steps else run.episodes) - self.bar.n)
        if resumed:  # the steps before the resume are no part of its rate
            self.bar.last_print_n = self.bar.n

    def say(self, line: str) -> None:
        self.bar.write(line)
        sys.stdout.flush()

    def episodes_finished(self, run: Run, returns: np.ndarray, lengths: np.ndarray, epsilon: float) -> None:
        first = run.episodes - len(returns) + 1
        for episode, episode_return, length in zip(range(first, run.episodes + 1), returns, lengths):
            self.rows.append(self.row(run, episode=episode, **{"return": float(episode_return)}, length=int(length),
                                      epsilon=round(epsilon, 4)))  # fmt: skip
            self.to_tensorboard(run, self.rows[-1])
        self.advance(run)
        recent = [row["return"] for row in self.rows[-20:]]
        postfix = {"return": f"{returns[-1]:.0f}", "mean20": f"{np.mean(recent):.0f}", "eps": f"{epsilon:.2f}"}
        if self.in_steps:  # the bar counts env steps (and shows their rate): the episode count beside it
            postfix = {"episode": run.episodes} | postfix
        else:
            postfix["steps/s"] = f"{run.env_steps / self.seconds():.0f}"
        self.bar.set_postfix(postfix, refresh=False)
        if run.env_steps >= self.next_eval:
            self.next_eval = (run.env_steps // self.config.eval_every + 1) * self.config.eval_every
            self.evaluate(run)
        # Saved last, once this step's bookkeeping is done: a checkpoint resumes exactly from here.
        # (The episode count passed a multiple of checkpoint_every during this step.)
        if (first - 1) // self.config.checkpoint_every != run.episodes // self.config.checkpoint_every:
            self.save(run, self.paths.checkpoint(run.episodes))
        self.save_best_if_due(run)

    def row(self, run: Run, **fields) -> dict:
        """A CSV row at this env step; one holding only a final evaluation leaves the episode's fields empty."""
        return {name: "" for name in LOG_FIELDS} | fields | {
            "env_steps": run.env_steps, "loss": _rounded(run.loss), "mean_q": _rounded(run.mean_q),
            "wall_seconds": round(self.seconds(), 3)}  # fmt: skip

    def greedy_mean(self, run: Run, seeds_and_envs: tuple[list[int], list[gym.Env]]) -> float:
        seeds, envs = seeds_and_envs
        if not envs:  # made on first use
            envs.extend(make_single_env(self.config.env_id) for _ in seeds)
        return float(np.mean(run_episodes(run.agent.greedy_actions, envs, seeds)))

    def evaluate(self, run: Run) -> None:
        """The screen; at the threshold the larger check; and best.keras. Logged on the row of this env step."""
        if self.rows and self.rows[-1]["env_steps"] == run.env_steps:
            row = self.rows[-1]
        else:  # the final evaluation, steps after the last episode: a row of its own
            row = self.row(run)
            self.final_rows.append(row)
        self.last_eval_step = run.env_steps
        row["eval_return"] = screen = self.greedy_mean(run, self.screen)
        self.scalars(run.env_steps, {"eval/screen_return": screen})
        at_threshold = self.threshold is not None and screen >= self.threshold
        if at_threshold and self.screen_step is None:
            self.screen_step = run.env_steps
            self.say(f"screen: greedy evaluation {screen:.1f} >= {self.threshold:g} at episode {run.episodes}, env "
                     f"step {run.env_steps}; checking over {self.config.confirm_episodes} other episodes")  # fmt: skip
        if at_threshold and not self.passed_check:
            row["check_return"] = check = self.checked(run)
            if check >= self.threshold:
                self.pass_check(run, screen, check)
                return
            self.say(f"check over {self.config.confirm_episodes} greedy episodes: mean return {check:.1f}, "
                     "training on")  # fmt: skip
        if screen > self.best_eval:
            # Once a check has passed, best.keras only gives way to a model whose own check is as good.
            check = -math.inf
            if self.passed_check:
                row["check_return"] = check = self.checked(run)
            if check >= self.best_check:
                self.save_best(run, screen, check)

    def checked(self, run: Run) -> float:
        check = self.greedy_mean(run, self.check)
        self.scalars(run.env_steps, {"eval/check_return": check})
        return check

    def pass_check(self, run: Run, screen: float, check: float) -> None:
        self.passed_check, self.solved_step = True, run.env_steps
        self.save_best(run, screen, check)
        self.say(f"solved: check over {self.config.confirm_episodes} greedy episodes: mean return {check:.1f} >= "
                 f"{self.threshold:g} at episode {run.episodes}, env step {run.env_steps}, "
                 f"{self.seconds():.1f} s of training")  # fmt: skip
        if self.config.early_stop:
            self.stop = True  # finish() fills the bar: an early stop is the goal reached, not a crash
            self.bar.set_postfix_str(f"solved at episode {run.episodes}")
            return self.say("stopping")
        self.slow_down(run)
        self.say(f"training on with learning rate {self.config.solved_learning_rate:g}, "
                 f"target tau {self.config.solved_target_tau:g}")  # fmt: skip

    def slow_down(self, run: Run) -> None:
        # A DQN that trains on at full speed tends to unlearn a policy that works: a solved
        # policy rests on tiny differences between the two actions' values, smaller than the
        # error of a full-size step. With smaller steps it survives far more often, not always.
        run.agent.optimizer.learning_rate.assign(self.config.solved_learning_rate)
        run.agent.tau.assign(self.config.solved_target_tau)

    def save_best(self, run: Run, screen: float, check: float) -> None:
        self.best_eval, self.best_check, self.best_episode = screen, check, run.episodes
        self.best_weights = run.agent.q_network.get_weights()
        self.best_digest, self.best_due = weights_digest(run.agent.q_network), True

    def save_best_if_due(self, run: Run) -> None:
        """best.keras, saved after the step's periodic checkpoint: a resume from it repeats and skips nothing."""
        if self.best_due:
            self.best_due = False
            self.save(run, self.paths.best)

    def save(self, run: Run, path: Path) -> None:
        if path != self.paths.best and run.episodes not in self.checkpoints:
            self.checkpoints.append(run.episodes)
        save_checkpoint(path, run, self)
        if path != self.paths.best:
            write_log(self.paths.log, self.csv_rows())

    def csv_rows(self) -> list[dict]:
        """The episodes' rows, and the final evaluations' rows in their place (by env step)."""
        return sorted(self.rows + self.final_rows, key=lambda row: row["env_steps"])  # stable: episodes first

    def scalars(self, step: int, values: dict[str, float]) -> None:
        if self.writer is not None:
            with self.writer.as_default(step=step):
                for name, value in values.items():
                    tf.summary.scalar(name, value)

    def to_tensorboard(self, run: Run, row: dict) -> None:
        """An episode's scalars, named and meant as CleanRL's, against env steps."""
        values = {"charts/episodic_return": row["return"], "charts/episodic_length": row["length"],
                  "charts/epsilon": row["epsilon"], "charts/SPS": run.env_steps / self.seconds()}  # fmt: skip
        self.scalars(run.env_steps, values)

    def record_updates(self, run: Run) -> None:
        """TensorBoard: the loss and Q of each compiled update (train_every env steps), at its env step."""
        learn = run.agent.learn

        def learn_and_record(batches: Batch) -> tuple[float, float]:
            loss, mean_q = learn(batches)
            # Not CleanRL's losses/q_values (the mean Q(s, a) of the actions taken): the mean max_a Q(s, a) of
            # the call's last mini-batch after its updates. td_loss is the mean over the call's gradient steps.
            self.scalars(run.env_steps, {"losses/td_loss": loss, "losses/mean_max_q": mean_q})
            return loss, mean_q

        run.agent.learn = learn_and_record

    def finish(self, run: Run) -> None:
        """After the loop: an evaluation if the run ended on its budget, the last checkpoint, CSV, plot."""
        if self.signal is None and self.last_eval_step != run.env_steps:
            self.evaluate(run)  # every run that ends on its budget ends with an evaluation of its last network
        path = self.paths.checkpoint(run.episodes)
        if path == self.resumed_from:  # no episode since the resume: a name of its own, the old one stays
            path = path.with_name(f"{path.stem}_step_{run.env_steps}.keras")
        self.last_checkpoint = path
        self.save(run, path)
        self.save_best_if_due(run)
        fig = plot_rewards(self.csv_rows(), self.threshold, self.checkpoints, self.best_episode)
        atomic_write(self.paths.plot, fig.savefig)
        if self.signal is None:  # the run reached its end: the bar ends full
            self.advance(run)
            self.bar.total = self.bar.n
            self.bar.refresh()
        self.bar.close()
        for env in self.screen[1] + self.check[1]:
            env.close()
        if self.writer is not None:
            self.writer.flush()

    @contextlib.contextmanager
    def stopping_on_signals(self):
        """SIGINT (Ctrl-C) and SIGTERM end training after the current step, not in the middle of it; saves finish."""

        def handler(signum, frame):
            if not self.loop_over:
                self.signal, self.stop = self.signal or signum, True

        previous = {s: signal.signal(s, handler) for s in STOP_SIGNALS}
        try:
            yield
        finally:
            for s, old in previous.items():
                signal.signal(s, old)


def _rounded(value: float, digits: int = 5):
    return "" if math.isnan(value) else round(value, digits)


def train_and_save(config: Settings, models_dir=None, plots_dir=None, resume=None, progress=True, tensorboard=None,
                   name: str | None = None) -> RunLog:  # fmt: skip
    """Train with Part 2's bookkeeping, into a run of its own: checkpoints, best.keras, the CSV log, the plot.

    A new run goes to MODELS_DIR/NAME_N and PLOTS_DIR/NAME_N (models, plots, the env id by default). A resume
    goes on in its own run's folders from that run's latest checkpoint; from any other, it is a new run.
    Everything is checked before any folder is made.
    """
    check_settings(config)
    resume = resume and Path(resume)
    arrays, record = load_state(resume) if resume else ({}, None)
    if record is not None:
        check_resume(config, record, resume)
        tensorboard = record["run"]["tensorboard"] if tensorboard is None else tensorboard
    if tensorboard and importlib.util.find_spec("tensorboard") is None:
        raise ValueError("--tensorboard needs the tensorboard package: pip install tensorboard.")
    paths, note = run_paths(config, models_dir, plots_dir, name, resume, record)
    log = RunLog(config, paths, progress, bool(tensorboard))
    if note:
        log.say(note)
    # From here on a signal (set-up included) ends training after its step, and the saves complete.
    with log.stopping_on_signals():
        run = new_run(config)
        if record is not None:
            note = restore(run, log, resume, arrays, record)
            log.resumed_from = resume
            restore_best(run, log)
            if note:
                log.say(note)
            if log.passed_check:
                log.say(f"note: this run passed its check at env step {log.solved_step}, so it trains on with "
                        f"learning rate {config.solved_learning_rate:g} and target tau {config.solved_target_tau:g} "
                        "(the solved_* settings; learning_rate and target_tau apply before a check)")  # fmt: skip
        if log.writer is not None:
            log.record_updates(run)
        train(run, log)
        log.loop_over = True
        at_end = run.env_steps >= config.total_steps or run.episodes >= config.episodes
        if log.signal is not None and (at_end or (log.passed_check and config.early_stop)):
            log.signal = None  # it came after the last step: the run had ended and finishes as usual
        log.finish(run)
    run.envs.close()
    return log


def check_resume(config: Settings, record: dict, checkpoint: Path) -> None:
    """Refuse, before anything is written, a resume that cannot go on with these settings."""
    name, saved, state = checkpoint.name, record["config"], record["log"]
    for field, flag in (("env_id", "--env"), ("hidden_units", "--hidden-units")):
        had = tuple(saved[field]) if field == "hidden_units" else saved[field]
        if getattr(config, field) != had:
            raise ValueError(f"{flag} gives {field} {getattr(config, field)}, but {name}'s network was made for "
                             f"{had}: drop {flag} to resume it, or train a new run.")  # fmt: skip
    if record["model_digest"] != file_digest(checkpoint):
        raise ValueError(f"{checkpoint} and {state_path(checkpoint).name} are from different saves (a file was "
                         "replaced, or a save was cut short): resume from another checkpoint.")  # fmt: skip
    if record["env_steps"] % config.num_envs:  # train_every counts in steps of all envs together
        raise ValueError(f"--num-envs {config.num_envs} does not fit {name}: its {record['env_steps']} env steps "
                         "are not a multiple of it.")  # fmt: skip
    if state["passed_check"] and config.early_stop:
        raise ValueError(f"{name} comes from a run that passed its check at env step {state['solved_step']} and so "
                         "stops there; pass --no-early-stop to train it on with the solved_* step sizes.")  # fmt: skip
    steps, episodes = record["env_steps"], record["episodes"]
    where = f"{name} is at episode {episodes}, env step {steps}"
    budget = f"(--episodes {config.episodes}, --total-steps {config.total_steps})"
    if steps > last_step(config) or episodes > config.episodes:
        raise ValueError(f"{where}, past the budget {budget}: raise it to train on.")
    if (steps == last_step(config) or episodes == config.episodes) and state["last_eval_step"] == steps:
        raise ValueError(f"{where}: already at the budget {budget}; raise --episodes or --total-steps to train on.")


def last_step(config: Settings) -> int:
    """The env step a run ends at on its step budget: total_steps rounded up to a multiple of num_envs."""
    return -(-config.total_steps // config.num_envs) * config.num_envs


def restore_best(run: Run, log: RunLog) -> None:
    """A new run from a checkpoint starts with the best.keras its log names, from the state: it can be played."""
    if log.best_weights and file_digest(log.paths.best) != log.best_digest:
        model = keras.models.clone_model(run.agent.q_network)
        model.set_weights(log.best_weights)
        atomic_write(log.paths.best, model.save)


# --------------------------------------------------------------------------------------
# Saving and resuming. Every file is written to a temporary name in its folder and then
# renamed over the target, so an interrupted save never leaves a half-written file.
# A checkpoint is NAME.keras (the Q-network, plain Keras) and NAME.state.npz beside it:
# arrays and one JSON record, never pickle, holding everything the next step depends on.
# --------------------------------------------------------------------------------------
def atomic_write(path: Path, write) -> None:
    """Call write(temporary_path), then move the result to `path` in one step (os.replace)."""
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")  # the same suffix: Keras checks it
    try:
        write(str(tmp))
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def state_path(checkpoint: Path) -> Path:
    return checkpoint.with_suffix(".state.npz")


def weights_digest(model: keras.Model) -> str:
    """A fingerprint of a network's weights; a state file holds its model's, so the two cannot be mixed up."""
    return hashlib.sha256(b"".join(np.ascontiguousarray(w).tobytes() for w in model.get_weights())).hexdigest()


def file_digest(path: Path) -> str | None:
    try:
        return weights_digest(load_q_network(path))
    except ValueError:  # missing or unreadable
        return None


def saved_record(checkpoint: Path) -> dict:
    """The JSON record of the state beside a checkpoint (its settings, counters, ...), or {} without a readable one."""
    try:
        with np.load(state_path(checkpoint), allow_pickle=False) as state:
            return dict(json.loads(str(state["record"])))
    except Exception:
        return {}


def saved_env_steps(checkpoint: Path) -> int:
    """The env step a checkpoint was saved at, or -1 without a readable state."""
    return int(saved_record(checkpoint).get("env_steps", -1))


def trained_env_id(checkpoint: Path) -> str | None:
    """The env a checkpoint was trained on, from its state; None without one (a model file alone)."""
    return saved_record(checkpoint).get("config", {}).get("env_id")


def env_snapshot(run: Run) -> tuple[list[dict], np.ndarray] | None:
    """Each env's own state mid-episode (classic-control envs keep it in `.state`), or None."""
    snapshot = []
    for i, env in enumerate(run.envs.unwrapped.envs):
        core = env.unwrapped
        if not isinstance(getattr(core, "state", None), np.ndarray):
            return None
        limit = time_limit(env)
        snapshot.append({"state": core.state.tolist(), "elapsed_steps": limit and limit._elapsed_steps,
                         "steps_beyond_terminated": getattr(core, "steps_beyond_terminated", None),
                         "rng": core.np_random.bit_generator.state, "return": float(run.envs.episode_returns[i]),
                         "length": int(run.envs.episode_lengths[i])})  # fmt: skip
    return snapshot, run.states


def time_limit(env: gym.Env) -> gym.wrappers.TimeLimit | None:
    """The TimeLimit wrapper around an env, which counts the steps of the episode in progress."""
    while isinstance(env, gym.Wrapper) and not isinstance(env, gym.wrappers.TimeLimit):
        env = env.env
    return env if isinstance(env, gym.wrappers.TimeLimit) else None


def restore_envs(run: Run, snapshot: list[dict], states: np.ndarray) -> None:
    for i, (env, saved) in enumerate(zip(run.envs.unwrapped.envs, snapshot, strict=True)):
        core = env.unwrapped
        core.state = np.array(saved["state"])
        if saved["steps_beyond_terminated"] is not None:
            core.steps_beyond_terminated = saved["steps_beyond_terminated"]
        core.np_random.bit_generator.state = saved["rng"]
        if saved["elapsed_steps"] is not None:
            time_limit(env)._elapsed_steps = saved["elapsed_steps"]
        run.envs.episode_returns[i], run.envs.episode_lengths[i] = saved["return"], saved["length"]
    run.states = states.astype(run.states.dtype)


def save_checkpoint(path: Path, run: Run, log: RunLog) -> None:
    """Write `path` and its resume state beside it."""
    agent, memory = run.agent, run.memory
    arrays = {f"target_{i}": w for i, w in enumerate(agent.target_network.get_weights())}
    arrays |= {f"optimizer_{i}": v.numpy() for i, v in enumerate(agent.optimizer.variables)}
    if memory.transitions:  # the replay memory, oldest first
        dtypes = (np.float32, np.int32, np.float32, np.float32, bool)  # those of a sampled Batch
        columns = zip(Transition._fields, zip(*memory.transitions), dtypes)
        arrays |= {f"memory_{name}": np.array(column, dtype) for name, column, dtype in columns}
    arrays |= {f"best_{i}": w for i, w in enumerate(log.best_weights)}  # best.keras's network, see restore_best
    snapshot = env_snapshot(run)
    if snapshot is not None:
        arrays["env_observations"] = snapshot[1]
    record = {"run": log.paths.record(log.tensorboard), "config": dataclasses.asdict(run.config),
              "env_steps": run.env_steps, "episodes": run.episodes,
              "loss": run.loss, "mean_q": run.mean_q, "exploration_rng": run.rng.bit_generator.state,
              "replay_rng": memory.rng.bit_generator.state, "envs": snapshot and snapshot[0],
              "log": log.state(), "model_digest": weights_digest(agent.q_network)}  # fmt: skip
    arrays["record"] = np.array(json.dumps(record))

    def write_state(tmp):
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)

    atomic_write(state_path(path), write_state)
    atomic_write(path, agent.q_network.save)


def load_state(checkpoint: Path) -> tuple[dict[str, np.ndarray], dict]:
    """The arrays and the JSON record saved beside a checkpoint."""
    sidecar = state_path(checkpoint)
    if not checkpoint.is_file():
        raise ValueError(f"checkpoint {checkpoint} does not exist.")
    if not sidecar.is_file():
        raise ValueError(f"{checkpoint} has no {sidecar.name} beside it: it can be played, not resumed.")
    try:
        with np.load(sidecar, allow_pickle=False) as state:
            arrays = {name: state[name] for name in state.files}
        record = json.loads(str(arrays.pop("record")))
    except Exception:
        raise ValueError(f"{sidecar} is not a resume state written by this script.") from None
    if "run" not in record:
        raise ValueError(f"{sidecar} was written by an older version of this script: {checkpoint.name} can be "
                         "played, not resumed.")  # fmt: skip
    return arrays, record


def find_checkpoint(path: str | os.PathLike, to_resume: bool) -> Path:
    """A checkpoint, or a run's folder: its latest checkpoint to resume, its best.keras to play."""
    path = Path(path)
    if not path.is_dir():
        return path
    if not to_resume:
        if not (path / "best.keras").is_file():
            raise ValueError(f"{path} is a folder with no best.keras in it: give a .keras file to play.")
        return path / "best.keras"
    latest = max(path.glob("episode_*.keras"), key=saved_env_steps, default=None)
    if latest is None or saved_env_steps(latest) < 0:
        raise ValueError(f"{path} is a folder with no checkpoint to resume in it: give a .keras file.")
    return latest


def restore(run: Run, log: RunLog, checkpoint: Path, arrays: dict[str, np.ndarray], record: dict) -> str | None:
    """Load a checkpoint (checked by check_resume) into a fresh run and its log; a note if the episodes restart."""
    agent = run.agent
    try:
        agent.q_network.set_weights(load_q_network(checkpoint).get_weights())
        agent.target_network.set_weights([arrays[f"target_{i}"] for i in range(len(agent.target_network.weights))])
        for i, variable in enumerate(agent.optimizer.variables):
            if variable is not agent.optimizer.learning_rate:  # the settings' rate, see RunLog.load
                variable.assign(arrays[f"optimizer_{i}"])
        memory_fields = [f"memory_{name}" for name in Transition._fields]  # absent while the memory was empty
        memory = [arrays[name] for name in memory_fields] if memory_fields[0] in arrays else []
        for row in zip(*memory):
            run.memory.store(*row)
        run.rng.bit_generator.state = record["exploration_rng"]
        run.memory.rng.bit_generator.state = record["replay_rng"]
        run.env_steps, run.episodes = record["env_steps"], record["episodes"]
        run.loss, run.mean_q = record["loss"], record["mean_q"]
        log.load(record["log"], run)
        log.best_weights = [arrays[f"best_{i}"] for i in range(len(agent.q_network.weights))] if log.best_digest else []
        snapshot = record["envs"]
        if snapshot and len(snapshot) == run.config.num_envs:
            restore_envs(run, snapshot, arrays["env_observations"])
            return None
    except (KeyError, ValueError, TypeError):
        raise ValueError(f"cannot resume from {checkpoint}: its saved state does not fit this run.") from None
    return f"note: the episodes in progress at {checkpoint.name} could not be restored; they restart."


def load_q_network(path: str | os.PathLike, env: gym.Env | None = None) -> keras.Model:
    """Load a .keras Q-network safely (no embedded code runs) and check that it fits `env`."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"checkpoint {path} does not exist.")
    if not zipfile.is_zipfile(path):
        raise ValueError(f"{path} is not a Keras model file (.keras).")
    try:
        model = keras.models.load_model(path, compile=False, safe_mode=True)
    except Exception as error:
        if "safe_mode" in str(error):
            raise ValueError(f"{path} carries code (a Lambda layer); refusing to run it.") from None
        raise ValueError(f"{path} is not a loadable Keras model ({type(error).__name__}).") from None
    if env is not None:
        obs_dim, n_actions = env.observation_space.shape[0], int(env.action_space.n)
        if model.input_shape[1:] != (obs_dim,) or model.output_shape[1:] != (n_actions,):
            raise ValueError(
                f"{path} maps {model.input_shape[1:]} to {model.output_shape[1:]}, but "
                f"{env.spec.id} needs ({obs_dim},) to ({n_actions},)."
            )
    return model


def write_log(path: Path, rows: list[dict]) -> None:
    def write(tmp):
        with open(tmp, "w", newline="") as f:
            writer = csv.DictWriter(f, LOG_FIELDS)
            writer.writeheader()
            writer.writerows(rows)

    atomic_write(path, write)


def plot_rewards(rows: list[dict], threshold: float | None, checkpoints: list[int], best_episode, x: str = "episode"):
    """The training curve: returns, rolling mean, greedy evaluations, threshold, checkpoints."""
    from matplotlib.figure import Figure  # imported here: only needed once training is done

    episodes = [r for r in rows if r["episode"] != ""]  # not a final evaluation's row of its own
    xs = np.array([r[x] for r in episodes])
    returns = np.array([r["return"] for r in episodes], dtype=float)
    window = 20
    rolling = np.array([returns[max(0, i - window + 1) : i + 1].mean() for i in range(len(returns))])
    evals, episode = [], 0  # (x, eval_return, the episode count then)
    for r in rows:
        episode = r["episode"] or episode
        if r["eval_return"] != "":
            evals.append((r[x] if r[x] != "" else episode, r["eval_return"], episode))
    fig = Figure(figsize=(9, 4.5), layout="constrained")
    ax = fig.subplots()
    ax.plot(xs, returns, color="tab:blue", alpha=0.3, lw=1, label="return per episode")
    ax.plot(xs, rolling, color="tab:blue", lw=2, label=f"rolling mean ({window} episodes)")
    if evals:
        ax.plot([e[0] for e in evals], [e[1] for e in evals], "o-", color="tab:orange", ms=4, lw=1,
                label="greedy evaluation (mean)")  # fmt: skip
    if threshold is not None:
        ax.axhline(threshold, color="tab:green", ls="--", lw=1, label=f"solved ({threshold:g})")
    saved = set(checkpoints)
    marks = [r[x] for r in episodes if r["episode"] in saved]
    if marks:
        ax.plot(marks, np.full(len(marks), ax.get_ylim()[0]), "|", color="gray", ms=12, label="checkpoint")
    best = sorted((e for e in evals if e[2] == best_episode), key=lambda e: e[1])  # the best one at that count
    if best:
        ax.plot(best[-1][0], best[-1][1], "*", color="tab:red", ms=16, label=f"best.keras (episode {best_episode})")
    ax.set(xlabel=x.replace("_", " "), ylabel="return", title="DQN training")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    return fig


# --------------------------------------------------------------------------------------
# Playing a checkpoint headless (and an optional GIF of the first episode)
# --------------------------------------------------------------------------------------
def save_gif(frames: list, path: Path, fps: float, every: int = 2, scale: float = 0.5) -> None:
    """Write every `every`-th rgb_array frame, resized by `scale`, as a looping GIF in real time."""
    from PIL import Image  # Pillow comes with matplotlib

    images = [Image.fromarray(f) for f in frames[::every]]
    size = (int(images[0].width * scale), int(images[0].height * scale))
    images = [image.resize(size) for image in images]

    def write(tmp):
        images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:], duration=1000 * every / fps, loop=0)

    atomic_write(path, write)


def has_display() -> bool:
    """Whether a window can open: always on macOS and Windows, with an X or Wayland display on Linux."""
    return not sys.platform.startswith("linux") or bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def play(checkpoint: str | None, env_id: str | None = None, episodes: int = 10, seed: int = PLAY_SEED,
         max_steps: int | None = None, gif: str | None = None, human: bool = False,
         echo=print) -> list[float]:  # fmt: skip
    """Replay a checkpoint (or the random agent with checkpoint=None) with its greedy policy.

    Headless by default; `human` shows the episodes one after another in a window, in real time. Without
    `env_id`, the env the checkpoint was trained on (read from its state), else CartPole-v1.
    """
    env_id = env_id or (checkpoint and trained_env_id(Path(checkpoint))) or "CartPole-v1"
    if human and gif:
        raise ValueError("give --human or --gif, not both.")
    if human and not has_display():
        raise ValueError("--human needs a display and none was found (DISPLAY is not set): play headless, "
                         "or write an animation with --gif PATH.")  # fmt: skip
    if episodes <= 0:
        raise ValueError(f"episodes must be a positive whole number, got {episodes}.")
    if max_steps is not None and max_steps <= 0:
        raise ValueError(f"max_steps must be a positive whole number, got {max_steps}.")
    if gif is not None and not Path(gif).resolve().parent.is_dir():
        raise ValueError(f"the folder of --gif {gif} does not exist.")
    if gif is not None and Path(gif).is_dir():
        raise ValueError(f"--gif {gif} is a folder: give a file name, such as {Path(gif) / 'agent.gif'}.")
    seeds = list(range(seed, seed + episodes))
    if human:  # one window, one episode after another
        envs = [make_single_env(env_id, "human", max_steps)]
    else:  # every episode side by side, headless
        envs = [make_single_env(env_id, "rgb_array" if gif and i == 0 else None, max_steps) for i in range(episodes)]
    if checkpoint is None:
        policy = random_policy(int(envs[0].action_space.n), seed)
    else:
        model = load_q_network(checkpoint, envs[0])
        policy = greedy_policy(model)
    frames = [] if gif else None
    if human:
        returns = [run_episodes(policy, envs, [s])[0] for s in seeds]
    else:
        returns = run_episodes(policy, envs, seeds, frames)
    fps = envs[0].metadata.get("render_fps", 50)
    for e in envs:
        e.close()
    for i, (s, r) in enumerate(zip(seeds, returns), 1):
        echo(f"episode {i} (seed {s}): return {r:g}")
    echo(f"mean return {np.mean(returns):.1f} over {episodes} episodes")
    if gif:
        save_gif(frames, Path(gif), fps)
        echo(f"wrote {gif}: the first episode, {len(frames) - 1} steps")
    return returns


# --------------------------------------------------------------------------------------
# Command line: every Settings field is a flag of the same name.
# --------------------------------------------------------------------------------------
def field_docs(cls) -> dict[str, str]:
    """The docstring under each dataclass field, read from the source (used as --help text)."""
    docs = {}
    for klass in reversed(cls.__mro__[:-1]):
        previous = None
        for node in ast.parse(inspect.getsource(klass)).body[0].body:
            if isinstance(node, ast.AnnAssign):
                previous = node.target.id
            elif isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant) and previous:
                docs[previous], previous = node.value.value, None
    return docs


ALIASES = {"env_id": ["--env"], "steps_per_execution": ["--gradient-steps"]}


def add_config_flags(parser: argparse.ArgumentParser) -> None:
    docs, defaults = field_docs(Settings), Settings()
    for f in dataclasses.fields(Settings):
        flags = ["--" + f.name.replace("_", "-"), *ALIASES.get(f.name, [])]
        help_text = f"{docs.get(f.name, '').rstrip('.')} (default: {getattr(defaults, f.name)})".replace("%", "%%")
        if f.type == "bool":
            parser.add_argument(*flags, action=argparse.BooleanOptionalAction, default=None, help=help_text)
        elif f.name == "hidden_units":  # the flag alone, with no width, gives a linear Q-function
            parser.add_argument(*flags, type=int, nargs="*", default=None, metavar="N", help=help_text)
        else:
            kind = {"int": int, "float": float, "str": str}[f.type]
            parser.add_argument(*flags, type=kind, default=None, help=help_text, dest=f.name)


class Parser(argparse.ArgumentParser):
    """argparse, telling a mistake in two lines (what is wrong, then where help is) instead of the usage."""

    def error(self, message: str):
        self.exit(2, f"error: {message}\nsee: python {self.prog} --help\n")


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(description="Deep Q-learning on CartPole-v1 with TensorFlow/Keras.")
    commands = parser.add_subparsers(dest="command", required=True)
    t = commands.add_parser(
        "train",
        help="train a DQN",
        description=(
            "Train a DQN. Each run gets folders of its own, MODELS_DIR/NAME_N and PLOTS_DIR/NAME_N (N counts up "
            "from 1): checkpoints episode_NNNN.keras and best.keras (the best greedy evaluation so far) in the "
            "first, the log training_log.csv and the plot rewards.png in the second."
        ),
    )
    t.add_argument("--preset", choices=sorted(PRESETS),
                   help="starting hyperparameters: ours (default) or the article's (article)")  # fmt: skip
    t.add_argument("--models-dir", help="where the runs' checkpoint folders go (default: models)")
    t.add_argument("--plots-dir", help="where the runs' log and plot folders go (default: plots)")
    t.add_argument("--name", help="the run's name, before its number (default: the env id, as in CartPole-v1_1)")
    t.add_argument("--resume", metavar="CHECKPOINT",
                   help="continue a run from any checkpoint it wrote (or its folder: the latest one), exactly where "
                        "it was: weights, target network, optimizer, replay memory, random streams, episodes in "
                        "progress and the CSV. From the run's latest checkpoint it goes on in the run's own folders; "
                        "from another, or with --name/--models-dir/--plots-dir, it is a new run. Its saved settings "
                        "apply, flags given override them")  # fmt: skip
    t.add_argument(
        "--tensorboard",
        action=argparse.BooleanOptionalAction,
        help="also write TensorBoard scalars to the run's plots folder (see: tensorboard --logdir plots)",
    )
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    add_config_flags(t)

    p = commands.add_parser("play", help="replay a checkpoint with its greedy policy (headless, or --human)")
    p.add_argument("checkpoint", nargs="?", help="a .keras file, e.g. models/cartpole_dqn.keras")
    p.add_argument("--random", action="store_true", help="play the random agent instead")
    p.add_argument("--env", help="environment id (default: the one the checkpoint was trained on, else CartPole-v1)")
    p.add_argument("--episodes", type=int, default=10, help="episodes to play (default: 10)")
    p.add_argument("--seed", type=int, default=PLAY_SEED,
                   help="seed of the first episode (default: the start of a block no training run uses)")  # fmt: skip
    p.add_argument("--max-steps", type=int, help="episode step limit, e.g. 5000 to lift CartPole's 500")
    p.add_argument("--gif", metavar="PATH", help="write an animation of the first episode")
    p.add_argument("--human", action="store_true", help="watch the episodes in a window (needs a display)")
    return parser


def config_from_args(args) -> Settings:
    if args.resume and args.preset:
        raise ValueError("--preset does not go with --resume: a resume trains on with its run's settings (flags "
                         "given override them).")  # fmt: skip
    base = PRESETS[args.preset or "default"]
    if args.resume:  # the settings the checkpoint was trained with
        saved = load_state(args.resume)[1]["config"]
        try:
            base = Settings(**{**saved, "hidden_units": tuple(saved["hidden_units"])})
        except TypeError:
            raise ValueError(f"{state_path(args.resume)} holds settings this script does not know.") from None
    given = {f.name: getattr(args, f.name) for f in dataclasses.fields(Settings)}
    overrides = {name: value for name, value in given.items() if value is not None}
    if "hidden_units" in overrides:
        overrides["hidden_units"] = tuple(overrides["hidden_units"])
    return dataclasses.replace(base, **overrides)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.command == "play":
            if args.random == (args.checkpoint is not None):
                raise ValueError("give either a CHECKPOINT to play or --random, not both or neither.")
            checkpoint = args.checkpoint and find_checkpoint(args.checkpoint, to_resume=False)
            play(checkpoint, args.env, args.episodes, args.seed, args.max_steps, args.gif, human=args.human)
            return 0
        args.resume = args.resume and find_checkpoint(args.resume, to_resume=True)
        config = config_from_args(args)
        log = train_and_save(config, args.models_dir, args.plots_dir, args.resume, not args.quiet, args.tensorboard,
                             args.name)  # fmt: skip
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # Ctrl-C while playing or starting up: nothing to save
        return 130
    if log.signal is not None:
        print(f"stopped by {signal.Signals(log.signal).name}: saved {log.last_checkpoint}, {log.paths.log} "
              f"and {log.paths.plot}")  # fmt: skip
        print(f"continue with: python dqn_cartpole.py train --resume {shlex.quote(str(log.last_checkpoint))}")
        return 128 + log.signal
    best = f"best greedy evaluation {log.best_eval:.1f} at episode {log.best_episode}"
    print(f"done: {log.paths.name}, {len(log.rows)} episodes; {best} -> {log.paths.best}")
    print(f"log: {log.paths.log}  plot: {log.paths.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
