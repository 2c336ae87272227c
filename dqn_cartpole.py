"""Deep Q-learning (DQN) on Gymnasium's CartPole-v1 with TensorFlow/Keras, in one file.

    python dqn_cartpole.py train                      # train, checkpoint, plot (seconds)
    python dqn_cartpole.py play models/cartpole_dqn.keras
    python dqn_cartpole.py play --random              # the random agent, for comparison

Read it top to bottom: configuration, environment, replay memory, Q-network, the update,
epsilon-greedy acting, evaluation, the training loop, saving, playing, and the command line.
"""

from __future__ import annotations

import time

PROCESS_START = time.time()  # before the heavy imports, so start-up time can be reported

import argparse  # noqa: E402
import ast  # noqa: E402
import contextlib  # noqa: E402
import csv  # noqa: E402
import dataclasses  # noqa: E402
import inspect  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import os  # noqa: E402
import signal  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import zipfile  # noqa: E402
from collections import deque  # noqa: E402
from collections.abc import Callable  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import NamedTuple  # noqa: E402

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402


@contextlib.contextmanager
def _quiet_stderr():
    """Silence file descriptor 2: TensorFlow 2.21's C++ start-up log ignores TF_CPP_MIN_LOG_LEVEL."""
    sys.stderr.flush()
    saved = os.dup(2)
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 2)
    try:
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)


os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
with _quiet_stderr():
    import keras  # noqa: E402
    import tensorflow as tf  # noqa: E402
    from keras import layers  # noqa: E402

# The network is tiny: extra threads only add synchronisation cost, and one thread keeps
# every run bit-for-bit reproducible on the CPU.
tf.config.threading.set_intra_op_parallelism_threads(1)
tf.config.threading.set_inter_op_parallelism_threads(1)


# --------------------------------------------------------------------------------------
# Configuration: every hyperparameter in one place; each field is also a CLI flag.
# --------------------------------------------------------------------------------------
@dataclass
class Config:
    env_id: str = "CartPole-v1"
    """Gymnasium environment id (needs a 1-D Box observation and Discrete actions)."""
    seed: int = 0
    """Seed for Python, NumPy, TensorFlow and the environments."""
    episodes: int = 1000
    """Most training episodes; training also stops at total_steps or once solved."""
    total_steps: int = 100_000
    """Most environment steps, counted over all parallel environments."""
    num_envs: int = 8
    """Environments stepped side by side, so one network call picks every env's action."""
    hidden_units: tuple[int, ...] = (128, 128)
    """Width of each hidden Dense(relu) layer of the Q-network."""
    learning_rate: float = 1e-3
    """Adam learning rate."""
    solved_learning_rate: float = 1e-4
    """With --no-early-stop: the learning rate from the first passed confirm check on."""
    gamma: float = 0.99
    """Discount factor of future rewards."""
    memory_size: int = 10_000
    """Replay memory capacity; the oldest transitions are evicted first."""
    batch_size: int = 128
    """Transitions per gradient step."""
    learning_starts: int = 1000
    """Transitions to collect before the first gradient step."""
    train_every: int = 8
    """Environment steps between two calls of the compiled training function."""
    gradient_steps: int = 4
    """Gradient steps done inside each call: gradient_steps / train_every of them per env step."""
    target_sync_every: int = 1
    """Gradient steps between two updates of the target network."""
    target_tau: float = 0.02
    """Each update sets target = tau * online + (1 - tau) * target: 1.0 is a hard copy."""
    solved_target_tau: float = 0.002
    """With --no-early-stop: target_tau from the first passed confirm check on."""
    loss: str = "huber"
    """TD loss: 'huber' or 'mse'."""
    max_grad_norm: float = 1.0
    """Clip each gradient to this global norm ('inf' disables clipping)."""
    epsilon_schedule: str = "linear"
    """'linear': from epsilon_start to epsilon_end over env steps; 'episode': x epsilon_decay per episode."""
    epsilon_start: float = 1.0
    """Exploration rate at the start of training."""
    epsilon_end: float = 0.05
    """Lowest exploration rate."""
    epsilon_decay_steps: int = 3000
    """Env steps the linear schedule takes to go from epsilon_start to epsilon_end."""
    epsilon_decay: float = 0.95
    """Factor applied to epsilon after every episode by the 'episode' schedule."""
    eval_every: int = 1000
    """Env steps between greedy evaluations (run when an episode ends)."""
    eval_episodes: int = 10
    """Greedy episodes per evaluation, on seeds training never uses."""
    confirm_episodes: int = 100
    """Greedy episodes of the check that must also reach the threshold, to stop early or slow down."""
    checkpoint_every: int = 25
    """Save models/episode_NNNN.keras every this many episodes."""
    early_stop: bool = True
    """Stop once solved: an evaluation, then confirm_episodes more, reach the reward threshold."""

    def validate(self) -> None:
        """Raise ValueError, with one sentence, for a setting that cannot work."""
        positive = (
            "episodes total_steps num_envs memory_size batch_size train_every gradient_steps "
            "target_sync_every epsilon_decay_steps eval_every eval_episodes confirm_episodes checkpoint_every"
        )
        for name in positive.split():
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be a positive whole number, got {getattr(self, name)}.")
        if not self.hidden_units or min(self.hidden_units) <= 0:
            raise ValueError(f"hidden_units must be one or more positive widths, got {self.hidden_units}.")
        for name in ("epsilon_start", "epsilon_end", "epsilon_decay"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must lie in [0, 1], got {getattr(self, name)}.")
        for name in ("target_tau", "solved_target_tau"):
            if not 0.0 < getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must lie in (0, 1], got {getattr(self, name)}.")
        if not 0.0 <= self.gamma < 1.0:
            raise ValueError(f"gamma must lie in [0, 1), got {self.gamma}.")
        for name in ("learning_rate", "solved_learning_rate"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}.")
        if not self.max_grad_norm > 0:
            raise ValueError(f"max_grad_norm must be positive (or 'inf'), got {self.max_grad_norm}.")
        if self.batch_size > self.memory_size:
            raise ValueError(f"batch_size ({self.batch_size}) cannot exceed memory_size ({self.memory_size}).")
        if self.learning_starts < self.batch_size:
            raise ValueError(
                f"learning_starts ({self.learning_starts}) must be at least batch_size ({self.batch_size})."
            )
        if self.train_every % self.num_envs:
            raise ValueError(f"train_every ({self.train_every}) must be a multiple of num_envs ({self.num_envs}).")
        if self.loss not in LOSSES:
            raise ValueError(f"loss must be one of {sorted(LOSSES)}, got {self.loss!r}.")
        if self.epsilon_schedule not in ("linear", "episode"):
            raise ValueError(f"epsilon_schedule must be 'linear' or 'episode', got {self.epsilon_schedule!r}.")


# The tutorial's own settings (see the article brief): one environment, a 4x16 network, MSE,
# lr 0.01, a gradient step after every env step, and no target network (a copy every step).
ARTICLE = Config(
    episodes=1000,
    total_steps=1_000_000,
    num_envs=1,
    hidden_units=(16, 16, 16, 16),
    learning_rate=0.01,
    solved_learning_rate=0.01,
    gamma=0.95,
    memory_size=10_000,
    batch_size=16,
    learning_starts=160,
    train_every=1,
    gradient_steps=1,
    target_sync_every=1,
    target_tau=1.0,
    solved_target_tau=1.0,
    loss="mse",
    max_grad_norm=math.inf,
    epsilon_schedule="episode",
    epsilon_start=0.4,
    epsilon_end=0.1,
    epsilon_decay=0.95,
    checkpoint_every=10,
)
PRESETS = {"default": Config(), "article": ARTICLE}


def seed_everything(seed: int) -> np.random.Generator:
    """Seed Python, NumPy and TensorFlow; return the generator the training loop draws from."""
    keras.utils.set_random_seed(seed)  # seeds random, np.random and TensorFlow
    return np.random.default_rng(seed)


# --------------------------------------------------------------------------------------
# Environment
# --------------------------------------------------------------------------------------
EVAL_SEED = 100_000  # evaluation episodes use seeds EVAL_SEED, EVAL_SEED + 1, ...
PLAY_SEED = 200_000  # `play` uses its own range, so a checkpoint is judged on unseen starts


def make_env(env_id: str, render_mode: str | None = None, max_steps: int | None = None) -> gym.Env:
    """Create a Gymnasium env, refusing any that this DQN cannot drive."""
    if render_mode == "rgb_array":
        os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # draw off-screen: no display needed
    try:
        env = gym.make(env_id, render_mode=render_mode, max_episode_steps=max_steps)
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
# Experience replay: a bounded FIFO memory of transitions, sampled uniformly at random.
# Training on random old transitions, not the latest few, breaks the strong correlation
# between consecutive steps that makes plain online Q-learning with a network unstable.
# --------------------------------------------------------------------------------------
class Batch(NamedTuple):
    """A mini-batch of transitions, one stacked array per field (a leading axis per sample)."""

    states: np.ndarray  # float32 (..., obs_dim)
    actions: np.ndarray  # int32 (...)
    rewards: np.ndarray  # float32 (...)
    next_states: np.ndarray  # float32 (..., obs_dim)
    terminated: np.ndarray  # float32 (...): 1.0 where next_state is terminal


class ReplayMemory:
    """A replay memory on collections.deque(maxlen=capacity): a full memory evicts the oldest."""

    def __init__(self, capacity: int, obs_dim: int, seed=None):
        self.transitions: deque[bytes] = deque(maxlen=capacity)
        self.obs_dim = obs_dim
        self.rng = np.random.default_rng(seed)

    def store(self, state, action, reward, next_state, terminated) -> None:
        # Each transition is one packed float32 row: state, action, reward, next_state,
        # terminated. Sampling then joins rows into one array instead of stacking five
        # fields of small arrays one by one, which keeps a 64-sample batch cheap.
        row = np.concatenate((state, (action, reward), next_state, (terminated,)), dtype=np.float32)
        self.transitions.append(row.tobytes())

    def __len__(self) -> int:
        return len(self.transitions)

    def sample(self, batch_size: int, batches: int | None = None) -> Batch:
        """Draw transitions uniformly with replacement; with `batches`, shape (batches, batch_size)."""
        count = batch_size * (batches or 1)
        if batch_size > len(self):
            raise ValueError(f"cannot sample {batch_size} transitions from a memory holding {len(self)}.")
        picks = self.rng.integers(len(self), size=count).tolist()
        # map() looks the rows up in C, twice as fast as a Python loop over the deque.
        rows = np.frombuffer(b"".join(map(self.transitions.__getitem__, picks)), dtype=np.float32)
        rows = rows.reshape((batch_size, -1) if batches is None else (batches, batch_size, -1))
        d = self.obs_dim
        return Batch(
            states=rows[..., :d],
            actions=rows[..., d].astype(np.int32),
            rewards=rows[..., d + 1],
            next_states=rows[..., d + 2 : 2 * d + 2],
            terminated=rows[..., 2 * d + 2],
        )


# --------------------------------------------------------------------------------------
# The Q-network: state in, one Q-value per action out, so one forward pass scores every
# action at once (the architecture of the Atari DQN paper).
# --------------------------------------------------------------------------------------
def build_q_network(
    observation_space: gym.spaces.Box, action_space: gym.spaces.Discrete, hidden_units=(64, 64)
) -> keras.Model:
    """An MLP from the env's observation to a linear Q-value for each of its actions."""
    inputs = keras.Input(shape=observation_space.shape, name="state")
    x = inputs
    for i, units in enumerate(hidden_units):
        x = layers.Dense(units, activation="relu", name=f"hidden_{i}")(x)
    q_values = layers.Dense(int(action_space.n), name="q_values")(x)
    return keras.Model(inputs, q_values, name="q_network")


# --------------------------------------------------------------------------------------
# The update: regress Q(s, a) towards r + gamma * max_a' Q_target(s', a').
# --------------------------------------------------------------------------------------
def td_targets(rewards, terminated, next_q_values, gamma: float):
    """TD targets: the bootstrap term is dropped only where s' is terminal.

    A time-limit truncation is *not* terminal: the pole was still up, so its value is
    bootstrapped like any other state. Only `terminated` zeroes the future.
    """
    return rewards + gamma * tf.reduce_max(next_q_values, axis=-1) * (1.0 - terminated)


LOSSES = {"huber": keras.losses.Huber, "mse": keras.losses.MeanSquaredError}


class DQN:
    """The online Q-network, its target network, the optimizer and the compiled update."""

    def __init__(self, observation_space, action_space, config: Config):
        self.gamma = config.gamma
        self.target_sync_every = config.target_sync_every
        self.target_tau = tf.Variable(config.target_tau, trainable=False)  # a variable: slow_down changes it
        self.q_network = build_q_network(observation_space, action_space, config.hidden_units)
        self.target_network = build_q_network(observation_space, action_space, config.hidden_units)
        self.target_network.set_weights(self.q_network.get_weights())
        clipnorm = None if math.isinf(config.max_grad_norm) else config.max_grad_norm
        self.optimizer = keras.optimizers.Adam(config.learning_rate, global_clipnorm=clipnorm)
        self.optimizer.build(self.q_network.trainable_variables)
        self.loss_fn = LOSSES[config.loss]()
        self.greedy_actions = greedy_policy(self.q_network)
        # Compiled once for any number of batches of any size: a concrete function skips
        # tf.function's per-call argument matching, which costs more than the network here.
        obs_shape = observation_space.shape
        spec = Batch(*(tf.TensorSpec((None, None, *shape), dtype) for shape, dtype in
                       [(obs_shape, tf.float32), ((), tf.int32), ((), tf.float32), (obs_shape, tf.float32),
                        ((), tf.float32)]))  # fmt: skip
        states = tf.TensorSpec((None, *obs_shape), tf.float32)
        self._train = tf.function(self._train_steps, jit_compile=True).get_concrete_function(spec, states)

    def td_loss(self, batch: Batch):
        """The loss between Q(s, a) of the actions taken and their TD targets."""
        targets = td_targets(batch.rewards, batch.terminated, self.target_network(batch.next_states), self.gamma)
        q_taken = tf.gather(self.q_network(batch.states), batch.actions, batch_dims=1)
        return self.loss_fn(targets, q_taken)

    # Straight-line TensorFlow, no Python `if` or `for` on tensors for AutoGraph to rewrite:
    # telling it so skips its source-to-source pass here, about a quarter of a second of start-up.
    @tf.autograph.experimental.do_not_convert
    def _gradient_step(self, batch: Batch):
        with tf.GradientTape() as tape:
            loss = self.td_loss(batch)
        grads = tape.gradient(loss, self.q_network.trainable_variables)
        self.optimizer.apply(grads, self.q_network.trainable_variables)
        # The target network trails the online one (a hard copy every C steps, or with
        # tau < 1 a small step towards it), so the regression target does not jump with
        # every update: the crucial difference from plain Q-learning with a network.
        # The price is speed: values can only grow as fast as the target follows. Starting
        # from zero, Q(s) climbs towards 1 / (1 - gamma) at about tau * (1 - gamma) per
        # gradient step, so tau (or 1 / C) sets how many steps a reward takes to reach
        # states far from it; CartPole is solved once Q sees the cart drift ~100 steps ahead.
        # Every target_sync_every steps, and as a 0/1 factor rather than an `if`: tau is 0
        # (the target stays as it is) on the steps in between.
        synced = tf.cast(self.optimizer.iterations % self.target_sync_every == 0, tf.float32)
        tau = synced * self.target_tau
        for target, online in zip(self.target_network.weights, self.q_network.weights):
            target.assign(tau * online + (1.0 - tau) * target)
        return loss

    def train(self, batches: Batch, states: np.ndarray) -> tuple[float, np.ndarray]:
        """Run one gradient step per mini-batch in `batches` (leading axis) in one XLA call.

        A call into TensorFlow costs hundreds of microseconds here, more than a gradient
        step on this small network: doing many steps per call amortises that. For the same
        reason the call also returns the greedy actions for `states` under the updated
        network: the training loop passes the states its envs are in, so its next step
        needs no call of its own. Returns the mean TD loss over the steps and those actions.
        """
        loss, actions = self._train(Batch(*(tf.constant(field) for field in batches)), tf.constant(states, tf.float32))
        return float(loss), actions.numpy()

    def slow_down(self, learning_rate: float, target_tau: float) -> None:
        """Take smaller steps from now on: a new learning rate and target_tau, no recompiling."""
        self.optimizer.learning_rate.assign(learning_rate)
        self.target_tau.assign(target_tau)

    def _train_steps(self, batches: Batch, states):
        steps = tf.shape(batches.rewards)[0]
        total = tf.constant(0.0)
        for k in tf.range(steps):
            total += self._gradient_step(Batch(*(field[k] for field in batches)))
        return total / tf.cast(steps, tf.float32), argmax_actions(self.q_network, states)


# --------------------------------------------------------------------------------------
# Acting: epsilon-greedy over the parallel envs, and the exploration schedules.
# --------------------------------------------------------------------------------------
def epsilon_at(config: Config, env_steps: int, episodes: int) -> float:
    """The exploration rate after `env_steps` steps and `episodes` finished episodes."""
    if config.epsilon_schedule == "episode":  # the tutorial's: multiply by a factor per episode
        return max(config.epsilon_end, config.epsilon_start * config.epsilon_decay**episodes)
    fraction = min(1.0, env_steps / config.epsilon_decay_steps)
    return (1.0 - fraction) * config.epsilon_start + fraction * config.epsilon_end


def select_actions(greedy: Callable, states: np.ndarray, epsilon: float, n_actions: int, rng) -> np.ndarray:
    """Epsilon-greedy: a random action with probability epsilon, else the greedy one."""
    explore = rng.random(len(states)) < epsilon
    random_actions = rng.integers(n_actions, size=len(states))
    if explore.all():  # skip the network call while exploring fully
        return random_actions
    return np.where(explore, random_actions, greedy(states))


# --------------------------------------------------------------------------------------
# Evaluation and playing: several episodes side by side, one network call per step.
# --------------------------------------------------------------------------------------
def run_episodes(policy: Callable, envs: list[gym.Env], seeds: list[int], frames: list | None = None) -> list[float]:
    """Play one episode in each env, side by side, with `policy` (batch of states -> actions).

    Returns the episode returns. With `frames`, envs[0] (made with render_mode="rgb_array")
    is rendered after every step and its frames appended to the list.
    """
    states = np.stack([env.reset(seed=seed)[0] for env, seed in zip(envs, seeds)]).astype(np.float32)
    returns = np.zeros(len(envs))
    running = np.ones(len(envs), dtype=bool)
    if frames is not None:
        frames.append(envs[0].render())
    while running.any():
        actions = policy(states)
        for i in np.flatnonzero(running):
            state, reward, terminated, truncated, _ = envs[i].step(int(actions[i]))
            states[i] = state
            returns[i] += reward
            running[i] = not (terminated or truncated)
            if frames is not None and i == 0:
                frames.append(envs[0].render())
    return returns.tolist()


def argmax_actions(q_network: keras.Model, states):
    """The greedy action argmax_a Q(s, a) of each state in a batch, as TensorFlow ops."""
    return tf.argmax(q_network(states), axis=-1, output_type=tf.int32)


def greedy_policy(q_network: keras.Model) -> Callable[[np.ndarray], np.ndarray]:
    """argmax_a Q(s, a) for a batch of states, as one compiled call for the whole batch."""
    states = tf.TensorSpec((None, *q_network.input_shape[1:]), tf.float32)
    act = tf.function(lambda s: argmax_actions(q_network, s), jit_compile=True)
    # This call runs once per step of every evaluation and played episode (in training, the
    # train call mostly supplies the actions), where overhead costs more than the network:
    # a concrete function skips tf.function's per-call argument matching, and XLA fuses the
    # layers into a few kernels (a little faster per call than the plain graph here, at the
    # price of about 0.1 s of compiling for each new batch size).
    act = act.get_concrete_function(states)
    return lambda batch: act(tf.constant(batch, tf.float32)).numpy()


def random_policy(n_actions: int, seed: int) -> Callable:
    rng = np.random.default_rng(seed)
    return lambda states: rng.integers(n_actions, size=len(states))


# --------------------------------------------------------------------------------------
# Saving: every file is written to a temporary name in its folder, then renamed over the
# target, so an interrupted save never leaves a truncated file where a good one was.
# --------------------------------------------------------------------------------------
UMASK = os.umask(0o022)
os.umask(UMASK)


def atomic_write(path: Path, write: Callable[[str], object]) -> None:
    """Call write(temp_path) and move the result to `path` in one step (os.replace)."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=path.suffix)
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o666 & ~UMASK)  # mkstemp makes files private; give them the usual mode
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.remove(tmp)
        raise


def state_path(checkpoint: Path) -> Path:
    """The file beside a checkpoint that holds what resuming needs beyond the weights."""
    return checkpoint.with_suffix(".state.npz")


def save_checkpoint(path: Path, agent: DQN, progress: dict) -> None:
    """Write `path` (.keras, plain Keras) and its resume state beside it."""
    arrays = {f"target_{i}": w for i, w in enumerate(agent.target_network.get_weights())}
    arrays |= {f"optimizer_{i}": v.numpy() for i, v in enumerate(agent.optimizer.variables)}
    arrays["progress"] = np.array(json.dumps(progress))

    def write_state(tmp):
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)

    atomic_write(state_path(path), write_state)
    atomic_write(path, agent.q_network.save)


def load_q_network(path: str | os.PathLike, env: gym.Env | None = None) -> keras.Model:
    """Load a .keras Q-network safely (no embedded code runs) and check it fits `env`."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"checkpoint {path} does not exist.")
    if not zipfile.is_zipfile(path):
        raise ValueError(f"{path} is not a Keras model file (.keras).")
    try:
        with _quiet_stderr():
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


LOG_FIELDS = ["episode", "env_steps", "return", "length", "epsilon", "loss", "eval_return", "wall_seconds"]


def write_log(path: Path, rows: list[dict]) -> None:
    def write(tmp):
        with open(tmp, "w", newline="") as f:
            writer = csv.DictWriter(f, LOG_FIELDS)
            writer.writeheader()
            writer.writerows(rows)

    atomic_write(path, write)


def plot_rewards(rows: list[dict], threshold: float | None, checkpoints: list[int], best_episode):
    """The training curve: returns, rolling mean, greedy evaluations, threshold, checkpoints."""
    from matplotlib.figure import Figure  # imported here: only needed once training is done

    episodes = np.array([r["episode"] for r in rows])
    returns = np.array([r["return"] for r in rows], dtype=float)
    window = 20
    rolling = np.array([returns[max(0, i - window + 1) : i + 1].mean() for i in range(len(returns))])
    evals = [(r["episode"], r["eval_return"]) for r in rows if r["eval_return"] != ""]

    fig = Figure(figsize=(9, 4.5), layout="constrained")
    ax = fig.subplots()
    ax.plot(episodes, returns, color="tab:blue", alpha=0.3, lw=1, label="return per episode")
    ax.plot(episodes, rolling, color="tab:blue", lw=2, label=f"rolling mean ({window} episodes)")
    if evals:
        ax.plot(*zip(*evals), "o-", color="tab:orange", ms=4, lw=1, label="greedy evaluation (mean)")
    if threshold is not None:
        ax.axhline(threshold, color="tab:green", ls="--", lw=1, label=f"solved ({threshold:g})")
    marks = [e for e in checkpoints if e <= episodes.max(initial=0)]
    if marks:
        ax.plot(marks, np.full(len(marks), ax.get_ylim()[0]), "|", color="gray", ms=12, label="checkpoint")
    best = [(e, v) for e, v in evals if e == best_episode]
    if best:
        ax.plot(*best[0], "*", color="tab:red", ms=16, label=f"best.keras (episode {best_episode})")
    ax.set(xlabel="episode", ylabel="return", title="DQN training")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    return fig


# --------------------------------------------------------------------------------------
# The training loop
# --------------------------------------------------------------------------------------
@dataclass
class RunPaths:
    models_dir: Path
    plots_dir: Path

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

    def existing_run(self) -> list[Path]:
        """Files of an earlier run that a new run would overwrite or mix with."""
        found = [self.best, self.log] + sorted(self.models_dir.glob("episode_*.keras"))
        return [p for p in found if p.exists()]

    def prepare(self) -> None:
        """Create both folders and prove they can be written, before any training starts."""
        for folder in (self.models_dir, self.plots_dir):
            try:
                folder.mkdir(parents=True, exist_ok=True)
                with tempfile.TemporaryFile(dir=folder):
                    pass
            except OSError as error:
                raise ValueError(f"cannot write to folder {folder} ({error.strerror}).") from None


class StopRequest:
    """Turns SIGINT/SIGTERM into a flag the loop checks after each step."""

    def __init__(self):
        self.signal: int | None = None

    def __call__(self, signum, frame):
        self.signal = signum

    @contextlib.contextmanager
    def installed(self):
        previous = {s: signal.signal(s, self) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            yield self
        finally:
            for s, handler in previous.items():
                signal.signal(s, handler)


@dataclass
class TrainResult:
    rows: list[dict]
    best_eval: float
    best_episode: int | None
    solved_step: int | None
    interrupted: int | None  # the signal number that stopped training, if any
    last_checkpoint: Path | None


def train(
    config: Config,
    models_dir="models",
    plots_dir="plots",
    resume: str | os.PathLike | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> TrainResult:
    """Train a DQN, checkpoint it, keep the best by greedy evaluation, write the log and plot."""
    from tqdm.auto import tqdm  # the notebook widget in Jupyter, a text bar in a shell

    config.validate()
    paths = RunPaths(Path(models_dir), Path(plots_dir))
    env = make_env(config.env_id)
    threshold = env.spec.reward_threshold
    start = {"episode": 0, "env_steps": 0, "wall_seconds": 0.0, "rows": [], "best_eval": -math.inf,
             "best_episode": None, "checkpoints": [], "passed_check": False}  # fmt: skip
    paths.prepare()
    if resume is None:
        clash = paths.existing_run()
        if clash and not overwrite:
            raise ValueError(
                f"{clash[0]} belongs to an earlier run; pass --overwrite to replace that run, "
                "--resume CHECKPOINT to continue it, or --models-dir/--plots-dir to train elsewhere."
            )
        for old in clash:  # --overwrite: the earlier run's files go, the shipped checkpoint stays
            old.unlink()
            state_path(old).unlink(missing_ok=True)

    rng = seed_everything(config.seed)
    agent = DQN(env.observation_space, env.action_space, config)
    if resume is not None:
        start = restore(agent, Path(resume), env)
    memory = ReplayMemory(config.memory_size, env.observation_space.shape[0], seed=[config.seed, start["env_steps"]])
    envs = [env] + [make_env(config.env_id) for _ in range(config.num_envs - 1)]
    states = np.stack([e.reset(seed=config.seed + i + start["env_steps"])[0] for i, e in enumerate(envs)]).astype(
        np.float32
    )
    episode_returns = np.zeros(config.num_envs)
    episode_lengths = np.zeros(config.num_envs, dtype=int)
    n_actions = int(env.action_space.n)

    episode, env_steps = start["episode"], start["env_steps"]
    rows, checkpoints = start["rows"], start["checkpoints"]
    best_eval, best_episode = start["best_eval"], start["best_episode"]
    passed_check = start.get("passed_check", False)  # absent from checkpoints of older versions
    if passed_check:  # resuming a run that had passed: it goes on with the smaller steps
        agent.slow_down(config.solved_learning_rate, config.solved_target_tau)
    next_eval = (env_steps // config.eval_every + 1) * config.eval_every
    loss, solved_step, stop_now, next_greedy = math.nan, None, False, None
    eval_seeds = list(range(EVAL_SEED, EVAL_SEED + config.eval_episodes))
    eval_envs = [make_env(config.env_id) for _ in eval_seeds]
    # "Solved" for CartPole-v1 means a mean of 475 over 100 episodes. Ten evaluation
    # episodes are a cheap, noisy screen, so a larger check follows the first that pass.
    confirm_seeds = list(range(EVAL_SEED, EVAL_SEED + config.confirm_episodes))
    confirm_envs = [make_env(config.env_id) for _ in confirm_seeds] if threshold is not None else []
    t0 = time.perf_counter() - start["wall_seconds"]

    def progress_state(epsilon):
        return {"config": dataclasses.asdict(config), "episode": episode, "env_steps": env_steps,
                "epsilon": epsilon, "wall_seconds": time.perf_counter() - t0, "rows": rows,
                "best_eval": best_eval, "best_episode": best_episode, "checkpoints": checkpoints,
                "passed_check": passed_check}  # fmt: skip

    bar = tqdm(total=config.episodes, initial=episode, disable=not progress, unit="ep", dynamic_ncols=True)
    stop = StopRequest()
    with stop.installed():
        while episode < config.episodes and env_steps < config.total_steps and stop.signal is None:
            epsilon = epsilon_at(config, env_steps, episode)
            # The last train call, if it came right before, already worked out the greedy actions.
            greedy = agent.greedy_actions if next_greedy is None else lambda _: next_greedy  # noqa: B023 (used at once)
            actions = select_actions(greedy, states, epsilon, n_actions, rng)
            finished = []
            for i, e in enumerate(envs):
                next_state, reward, terminated, truncated, _ = e.step(int(actions[i]))
                # Store `terminated`, not `terminated or truncated`: see td_targets.
                memory.store(states[i], actions[i], reward, next_state, terminated)
                episode_returns[i] += reward
                episode_lengths[i] += 1
                if terminated or truncated:  # either way the episode is over
                    finished.append((episode_returns[i], episode_lengths[i]))
                    episode_returns[i], episode_lengths[i] = 0.0, 0
                    next_state, _ = e.reset()
                states[i] = next_state
            env_steps += config.num_envs
            next_greedy = None  # the actions of the states before this step are stale now

            if len(memory) >= config.learning_starts and env_steps % config.train_every == 0:
                batches = memory.sample(config.batch_size, batches=config.gradient_steps)
                loss, next_greedy = agent.train(batches, states)

            for episode_return, length in finished:
                episode += 1
                row = {"episode": episode, "env_steps": env_steps, "return": float(episode_return),
                       "length": int(length), "epsilon": round(epsilon, 4),
                       "loss": "" if math.isnan(loss) else round(loss, 5), "eval_return": "",
                       "wall_seconds": round(time.perf_counter() - t0, 3)}  # fmt: skip
                rows.append(row)
                if env_steps >= next_eval:
                    next_eval = (env_steps // config.eval_every + 1) * config.eval_every
                    row["eval_return"] = float(np.mean(run_episodes(agent.greedy_actions, eval_envs, eval_seeds)))
                    if row["eval_return"] > best_eval:
                        best_eval, best_episode = row["eval_return"], episode
                        save_checkpoint(paths.best, agent, progress_state(epsilon))
                    if threshold is not None and row["eval_return"] >= threshold and solved_step is None:
                        solved_step = env_steps
                        bar.write(
                            f"solved: greedy evaluation {row['eval_return']:.1f} >= {threshold:g} at episode "
                            f"{episode}, env step {env_steps}, {time.perf_counter() - t0:.1f} s of training, "
                            f"{time.time() - PROCESS_START:.1f} s since start"
                        )
                        sys.stdout.flush()
                    if confirm_envs and row["eval_return"] >= threshold and not passed_check:
                        confirmed = float(np.mean(run_episodes(agent.greedy_actions, confirm_envs, confirm_seeds)))
                        passed_check = confirmed >= threshold
                        stop_now = passed_check and config.early_stop
                        verdict = "stopping" if stop_now else "training on"
                        if passed_check and not stop_now:
                            # A DQN that trains on at full speed tends to unlearn a policy that works
                            # (in one collapsed run its Q-values had drifted from 100, what a pole that
                            # never falls is worth at gamma 0.99, to over 200). With smaller steps a solved
                            # policy survives far more often, though not always: README, "Staying solved".
                            agent.slow_down(config.solved_learning_rate, config.solved_target_tau)
                            verdict += (f" with learning rate {config.solved_learning_rate:g}, "
                                        f"target tau {config.solved_target_tau:g}")  # fmt: skip
                        bar.write(f"check over {len(confirm_envs)} greedy episodes: mean return {confirmed:.1f}, "
                                  + verdict)  # fmt: skip
                        if passed_check and best_episode != episode:  # passed, though an earlier evaluation scored more
                            best_eval, best_episode = row["eval_return"], episode
                            save_checkpoint(paths.best, agent, progress_state(epsilon))
                if episode % config.checkpoint_every == 0:
                    checkpoints.append(episode)
                    save_checkpoint(paths.checkpoint(episode), agent, progress_state(epsilon))
                    write_log(paths.log, rows)
                bar.update()
                recent = [r["return"] for r in rows[-20:]]
                bar.set_postfix(return_=f"{episode_return:.0f}", mean20=f"{np.mean(recent):.0f}",
                                eps=f"{epsilon:.2f}", steps_s=f"{env_steps / (time.perf_counter() - t0):.0f}",
                                refresh=False)  # fmt: skip
                if stop_now or episode >= config.episodes:
                    break
            if stop_now:
                break
    bar.close()

    last_checkpoint = paths.checkpoint(episode)
    if episode not in checkpoints:  # a final checkpoint: a stopped run loses nothing
        checkpoints.append(episode)
        save_checkpoint(last_checkpoint, agent, progress_state(epsilon_at(config, env_steps, episode)))
    write_log(paths.log, rows)
    fig = plot_rewards(rows, threshold, checkpoints, best_episode)
    atomic_write(paths.plot, fig.savefig)
    for e in envs + eval_envs + confirm_envs:
        e.close()
    return TrainResult(rows, best_eval, best_episode, solved_step, stop.signal, last_checkpoint)


def load_state(checkpoint: str | os.PathLike) -> tuple[dict[str, np.ndarray], dict]:
    """The resume state saved beside a checkpoint: its arrays and its progress record."""
    checkpoint = Path(checkpoint)
    sidecar = state_path(checkpoint)
    if not checkpoint.is_file():
        raise ValueError(f"checkpoint {checkpoint} does not exist.")
    if not sidecar.is_file():
        raise ValueError(f"{checkpoint} has no {sidecar.name} beside it: it can be played, not resumed.")
    try:
        with np.load(sidecar) as state:
            arrays = {name: state[name] for name in state.files}
        return arrays, json.loads(str(arrays.pop("progress")))
    except Exception:
        raise ValueError(f"{sidecar} is not a resume state written by this script.") from None


def resume_config(checkpoint: str | os.PathLike) -> Config:
    """The configuration a checkpoint was trained with."""
    saved = load_state(checkpoint)[1]["config"]
    try:
        return Config(**{**saved, "hidden_units": tuple(saved["hidden_units"])})
    except TypeError:
        raise ValueError(f"{state_path(Path(checkpoint))} holds settings this script does not know.") from None


def restore(agent: DQN, checkpoint: str | os.PathLike, env: gym.Env) -> dict:
    """Load what save_checkpoint wrote into `agent`; return the saved progress record."""
    arrays, progress = load_state(checkpoint)
    q_network = load_q_network(checkpoint, env)
    try:
        agent.q_network.set_weights(q_network.get_weights())
        agent.target_network.set_weights([arrays[f"target_{i}"] for i in range(len(agent.target_network.weights))])
        for i, variable in enumerate(agent.optimizer.variables):
            if variable is not agent.optimizer.learning_rate:  # a --learning-rate given now wins
                variable.assign(arrays[f"optimizer_{i}"])
    except (KeyError, ValueError):
        raise ValueError(f"cannot resume from {checkpoint}: its saved state does not fit this network.") from None
    return progress


# --------------------------------------------------------------------------------------
# Playing a checkpoint headless (and an optional GIF of the first episode)
# --------------------------------------------------------------------------------------
def save_gif(frames: list, path: Path, every: int = 2, scale: float = 0.5) -> None:
    """Write every `every`-th rgb_array frame, resized by `scale`, as a looping GIF."""
    from PIL import Image  # Pillow comes with matplotlib

    images = [Image.fromarray(f) for f in frames[::every]]
    size = (int(images[0].width * scale), int(images[0].height * scale))
    images = [image.resize(size) for image in images]
    fps = 50 / every  # CartPole advances 0.02 s per step: play it in real time

    def write(tmp):
        images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:], duration=1000 / fps, loop=0)

    atomic_write(path, write)


def play(
    checkpoint: str | None,
    env_id: str = "CartPole-v1",
    episodes: int = 10,
    seed: int = PLAY_SEED,
    max_steps: int | None = None,
    gif: str | None = None,
    echo: Callable[[str], None] = print,
) -> list[float]:
    """Replay a checkpoint (or the random agent with checkpoint=None) with its greedy policy."""
    if episodes <= 0:
        raise ValueError(f"episodes must be a positive whole number, got {episodes}.")
    if max_steps is not None and max_steps <= 0:
        raise ValueError(f"max_steps must be a positive whole number, got {max_steps}.")
    if gif is not None and not Path(gif).resolve().parent.is_dir():
        raise ValueError(f"the folder of --gif {gif} does not exist.")
    seeds = list(range(seed, seed + episodes))
    envs = [make_env(env_id, "rgb_array" if gif and i == 0 else None, max_steps) for i in range(episodes)]
    if checkpoint is None:
        policy = random_policy(int(envs[0].action_space.n), seed)
    else:
        policy = greedy_policy(load_q_network(checkpoint, envs[0]))
    frames = [] if gif else None
    returns = run_episodes(policy, envs, seeds, frames)
    for e in envs:
        e.close()
    for i, (s, r) in enumerate(zip(seeds, returns), 1):
        echo(f"episode {i} (seed {s}): return {r:g}")
    echo(f"mean return {np.mean(returns):.1f} over {episodes} episodes")
    if gif:
        save_gif(frames, Path(gif))
        echo(f"wrote {gif}: the first episode, {len(frames) - 1} steps")
    return returns


# --------------------------------------------------------------------------------------
# Command line: every Config field is a flag of the same name.
# --------------------------------------------------------------------------------------
def field_docs(cls) -> dict[str, str]:
    """The docstring under each dataclass field, read from the source (used as --help text)."""
    docs, previous = {}, None
    for node in ast.parse(inspect.getsource(cls)).body[0].body:
        if isinstance(node, ast.AnnAssign):
            previous = node.target.id
        elif isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant) and previous:
            docs[previous], previous = node.value.value, None
    return docs


def add_config_flags(parser: argparse.ArgumentParser) -> None:
    docs = field_docs(Config)
    for f in dataclasses.fields(Config):
        flags = ["--" + f.name.replace("_", "-")] + (["--env"] if f.name == "env_id" else [])
        help_text = f"{docs.get(f.name, '').rstrip('.')} (default: {getattr(Config(), f.name)})".replace("%", "%%")
        if f.type == "bool":
            parser.add_argument(*flags, action=argparse.BooleanOptionalAction, default=None, help=help_text)
        elif f.name == "hidden_units":
            parser.add_argument(*flags, type=int, nargs="+", default=None, metavar="N", help=help_text)
        else:
            kind = {"int": int, "float": float, "str": str}[f.type]
            parser.add_argument(*flags, type=kind, default=None, help=help_text)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description="Deep Q-learning on CartPole-v1 with TensorFlow/Keras.")
    commands = parser.add_subparsers(dest="command", required=True)

    t = commands.add_parser(
        "train",
        help="train a DQN",
        description=(
            "Train a DQN. Checkpoints go to MODELS_DIR/episode_NNNN.keras and MODELS_DIR/best.keras "
            "(the best greedy evaluation so far); the log and plot to PLOTS_DIR/training_log.csv and "
            "rewards.png. A folder holding an earlier run is refused unless --overwrite or --resume."
        ),
    )
    t.add_argument("--preset", choices=sorted(PRESETS), default="default",
                   help="starting hyperparameters: ours (default) or the tutorial's (article)")  # fmt: skip
    t.add_argument("--models-dir", help="where checkpoints go (default: models, or the folder of --resume)")
    t.add_argument("--plots-dir", default="plots", help="where the plot and CSV log go (default: plots)")
    t.add_argument("--overwrite", action="store_true", help="replace an earlier run's files in those folders")
    t.add_argument(
        "--resume", metavar="CHECKPOINT",
        help="continue a run from a checkpoint: weights, target network, optimizer, epsilon, counters "
             "and the CSV carry on (its saved settings apply; flags given override them). The replay "
             "memory is not saved: it refills from scratch before training continues.",
    )  # fmt: skip
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    add_config_flags(t)

    p = commands.add_parser("play", help="replay a checkpoint headless with its greedy policy")
    p.add_argument("checkpoint", nargs="?", help="a .keras file, e.g. models/cartpole_dqn.keras")
    p.add_argument("--random", action="store_true", help="play the random agent instead")
    p.add_argument("--env", default="CartPole-v1", help="environment id (default: CartPole-v1)")
    p.add_argument("--episodes", type=int, default=10, help="episodes to play (default: 10)")
    p.add_argument("--seed", type=int, default=PLAY_SEED, help=f"seed of the first episode (default: {PLAY_SEED})")
    p.add_argument("--max-steps", type=int, help="episode step limit, e.g. 5000 to lift CartPole's 500")
    p.add_argument("--gif", metavar="PATH", help="write an animation of the first episode")
    return parser


def config_from_args(args) -> Config:
    base = resume_config(args.resume) if args.resume else PRESETS[args.preset]
    overrides = {f.name: getattr(args, f.name) for f in dataclasses.fields(Config) if getattr(args, f.name) is not None}
    if "hidden_units" in overrides:
        overrides["hidden_units"] = tuple(overrides["hidden_units"])
    return dataclasses.replace(base, **overrides)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.command == "play":
            if args.random == (args.checkpoint is not None):
                raise ValueError("give either a CHECKPOINT to play or --random, not both or neither.")
            play(args.checkpoint, args.env, args.episodes, args.seed, args.max_steps, args.gif)
            return 0
        config = config_from_args(args)
        models_dir = args.models_dir or (Path(args.resume).parent if args.resume else "models")
        result = train(config, models_dir, args.plots_dir, args.resume, args.overwrite, not args.quiet)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # Ctrl-C while playing or starting up: nothing to save
        return 130
    paths = RunPaths(Path(models_dir), Path(args.plots_dir))
    if result.interrupted is not None:
        name = signal.Signals(result.interrupted).name
        print(f"stopped by {name}: saved {result.last_checkpoint}, {paths.log} and {paths.plot}")
        print(f"continue with: python dqn_cartpole.py train --resume {result.last_checkpoint}")
        return 128 + result.interrupted
    best = f"best greedy evaluation {result.best_eval:.1f} at episode {result.best_episode}"
    print(f"done: {len(result.rows)} episodes; {best} -> {paths.best}")
    print(f"log: {paths.log}  plot: {paths.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
