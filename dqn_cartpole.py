"""Deep Q-learning (DQN) on Gymnasium's CartPole-v1 with TensorFlow/Keras, in one file.

    python dqn_cartpole.py train                      # train, checkpoint, plot (seconds)
    python dqn_cartpole.py train --preset article     # the article's own hyperparameters
    python dqn_cartpole.py play models/cartpole_dqn.keras
    python dqn_cartpole.py play --random              # the random agent, for comparison

Read Part 1 after the notebook: the algorithm, in the notebook's order, runnable on its own as
`train(new_run(Config()))`. Part 2 is reference: evaluation, a run's folders, checkpoints and
resume, the log and plot, play and the command line. The plumbing block below the imports
(`compiled`) is reference too.
"""

from __future__ import annotations

import signal
import sys


class Stops:
    """The one policy for Ctrl-C, SIGTERM and SIGHUP (a closed terminal): each is noted, never raised, from the
    moment the command starts (or train_and_save, imported) to its end, so that no step, save or last line is cut
    short; training ends after the step it came in. A signal ignored (nohup) stays ignored. Only play, which saves
    nothing, asks for a KeyboardInterrupt instead (`raising`)."""

    def __init__(self):
        self.caught: list[int] = []
        self.previous: dict | None = None
        self.raising = False

    def install(self) -> bool:
        """Take the signals over; False where they are already (then the one who took them gives them back)."""
        if self.previous is not None:
            return False
        self.caught, self.previous = [], {}
        for number in (getattr(signal, name) for name in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, name)):
            try:
                if signal.getsignal(number) is not signal.SIG_IGN:
                    self.previous[number] = signal.signal(number, self.note)
            except ValueError:  # not the main thread: signals stay as they are
                pass
        return True

    def note(self, signum, frame) -> None:
        self.caught.append(signum)
        if self.raising:
            raise KeyboardInterrupt

    def restore(self) -> None:
        for number, handler in (self.previous or {}).items():
            signal.signal(number, handler)
        self.caught, self.previous = [], None


STOPS = Stops()
if __name__ == "__main__":
    STOPS.install()
try:
    import argparse
    import ast
    import contextlib
    import csv
    import dataclasses
    import hashlib
    import importlib.metadata
    import importlib.util
    import inspect
    import itertools
    import json
    import math
    import os
    import re
    import shlex
    import subprocess
    import time
    from collections import deque
    from pathlib import Path
    from typing import NamedTuple

    import gymnasium as gym
    import numpy as np
    from tqdm.auto import tqdm  # the notebook widget in Jupyter, a text bar in a shell
except ImportError as missing:  # a Python without requirements.txt (not .venv's): one line, not a traceback
    if __name__ != "__main__":
        raise
    sys.exit(f"error: {missing}: run the script with the Python that requirements.txt went into (the README's install)")


class Sink:
    """sys.stdout or sys.stderr as the script writes to them, every line and the progress bar: what cannot be
    written (a pipe whose reader is gone, a terminal that went away, a stream closed at start) is dropped, and the
    command goes on, saves and exits as it would have with the stream open."""

    def __init__(self, name: str):
        self.name, self.dead = name, False

    def write(self, text: str) -> int:
        stream = getattr(sys, self.name)
        if not self.dead and stream is not None:
            try:
                stream.write(text)
                stream.flush()
            except (OSError, ValueError):  # EPIPE, EIO, or a closed file
                self.dead = True
                with contextlib.suppress(OSError, ValueError, AttributeError):  # nothing left for the exit's flush
                    os.dup2(os.open(os.devnull, os.O_WRONLY), stream.fileno())
        return len(text)

    def flush(self) -> None:
        pass

    def fileno(self) -> int:  # the progress bar's terminal width
        return getattr(sys, self.name).fileno()


OUT, ERR = Sink("stdout"), Sink("stderr")


def say(line: str, sink: Sink = OUT) -> None:
    sink.write(f"{line}\n")


# ======================================================================================
# Plumbing, not the algorithm: `compiled`, which Part 1 uses. TensorFlow is loaded by load_tensorflow (Part 2's end):
tf = keras = layers = None  # on import, or by the command line once its flags are read (--help needs none of it)


# A signal that lands while oneDNN's JIT matrix kernels run can corrupt the heap (uxlfoundation/oneDNN#4845; glibc
# then aborts): a compiled call holds Ctrl-C, SIGTERM and SIGHUP (a closed terminal) until it returns. Windows has
# no signal masks, and no need, and no SIGHUP.
HOLD = getattr(signal, "pthread_sigmask", None)
STOP_SIGNALS = tuple(getattr(signal, name) for name in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, name))


def compiled(function):
    """`function` compiled by XLA, called with NumPy arrays: in Part 1, read `compiled(f)` as `f`, only faster.

    A call into TensorFlow has a fixed cost as large as a gradient step of this network or larger (notebook §11
    measures both): XLA fuses the small layers into a few kernels, and a concrete function skips tf.function's
    matching of its arguments.
    The first call fixes each argument's dtype and number of axes (the axes' sizes may vary) and compiles."""
    specs, concrete = None, None

    def call(*arrays):
        nonlocal specs, concrete
        if concrete is None:
            specs = [tf.TensorSpec([None] * np.ndim(a), np.asarray(a).dtype) for a in arrays]
            concrete = tf.function(function, input_signature=specs, jit_compile=True).get_concrete_function()
        tensors = [tf.constant(a, spec.dtype) for a, spec in zip(arrays, specs)]
        held = HOLD and HOLD(signal.SIG_BLOCK, STOP_SIGNALS)
        try:
            return concrete(*tensors)
        finally:
            if HOLD:
                HOLD(signal.SIG_SETMASK, held)

    return call


# ======================================================================================
# Part 1: the algorithm, piece by piece; each heading names the notebook section that explains it.


# Configuration: every hyperparameter, described by the string under it, and each also a flag (--target-tau for
# target_tau); the notebook's §14 sets them beside the article's.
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
    envs = gym.make_vec(
        env_id,
        num_envs,
        vectorization_mode="sync",
        max_episode_steps=max_steps,
        vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP},
    )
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
        picks = [self.rng.choice(len(self), batch_size, replace=False) for _ in range(num_batches)]
        batches = [[self.transitions[i] for i in pick] for pick in picks]  # num_batches lists of batch_size transitions

        def field(name: str, dtype=np.float32) -> np.ndarray:  # that field of each: (num_batches, batch_size, ...)
            return np.array([[getattr(t, name) for t in batch] for batch in batches], dtype)

        return Batch(
            field("state"), field("action", np.int32), field("next_state"), field("reward"), field("terminated")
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
# Part 2: around the algorithm. A map, following `python dqn_cartpole.py train --resume models/CartPole-v1_1`:
#   main -> train_command -> plan_run: where the run goes, decided once (the run's lock taken, run.json and the
#     checkpoint read, each once) and passed on as a Plan; config_from_args: the settings (the checkpoint's, then
#     the flags); TensorFlow loads; train_and_save: check_train refuses what cannot work, open_run makes (a fork)
#     or reclaims (in place) the run's folders, RunLog keeps its log, run_to_its_end builds the run (new_run,
#     resume_run) and trains it with Part 1's train, which hands RunLog each step's finished episodes: CSV rows,
#     screens and checks (judge decides), best.keras and checkpoints; at the end the last save, then last_lines.
#   Every line printed goes through OUT or ERR (Sink), every stop signal through STOPS, every file through
#   atomic_write, whose only failure is a SaveError.
# The words the comments use:
#   run: one training's two folders, MODELS/NAME_N and PLOTS/NAME_N; run.json (in the first) says where the second
#     is and names the run's latest checkpoint, where it left off; .owner (in the second) names the first.
#   at home: a run folder whose run.json names that very folder (not a copy, not moved).
#   in place: a resume that goes on in its own run's folders, from its latest, at home; anything else is a fork,
#     a new run from that checkpoint, which only reads its source (and so never moves its latest back).
#   screen: eval_episodes greedy episodes every eval_every env steps; check: confirm_episodes more, on other seeds,
#     after a screen at the threshold; solved: a passed check; standing: what the evaluations decided so far.
# ---- Settings of a run, and the article's preset --------------------------------------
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
    episodes=1000,
    total_steps=1_000_000,
    num_envs=1,
    hidden_units=(16, 16, 16, 16),
    learning_rate=0.01,
    gamma=0.95,
    double_dqn=False,
    memory_size=10_000,
    batch_size=16,
    learning_starts=160,
    train_every=1,
    steps_per_execution=1,
    target_tau=1.0,
    loss="mse",
    max_grad_norm=math.inf,
    epsilon_schedule="episode",
    epsilon_start=0.4,
    epsilon_decay=0.95,
    epsilon_end=0.1,
    solved_learning_rate=0.01,
    solved_target_tau=1.0,
    checkpoint_every=10,
)
PRESETS = {"default": Settings(), "article": ARTICLE}
RULES = [  # (fields, the test each must pass, what the test asks)
    (
        "episodes total_steps num_envs memory_size batch_size train_every steps_per_execution epsilon_decay_steps "
        "eval_every eval_episodes confirm_episodes checkpoint_every",
        lambda v: v > 0,
        "a positive whole number",
    ),
    ("seed", lambda v: v >= 0, "a whole number of at least 0"),
    ("epsilon_start epsilon_end epsilon_decay", lambda v: 0 <= v <= 1, "in [0, 1]"),
    ("gamma", lambda v: 0 <= v < 1, "in [0, 1)"),
    ("target_tau solved_target_tau", lambda v: 0 < v <= 1, "in (0, 1]"),
    ("learning_rate solved_learning_rate", lambda v: 0 < v < math.inf, "positive and finite"),
    ("max_grad_norm", lambda v: v > 0, "positive (inf: no clipping)"),
    ("hidden_units", lambda v: all(units > 0 for units in v), "positive widths (none at all: a linear Q)"),
    ("loss", lambda v: v in ("huber", "mse"), "'huber' or 'mse'"),
    ("epsilon_schedule", lambda v: v in ("linear", "episode"), "'linear' or 'episode'"),
]


def check_settings(config: Settings) -> None:
    """Raise ValueError, with one sentence that names the flag to change, for settings that cannot work."""
    for fields, test, wanted in RULES:
        for name in fields.split():
            if not test(getattr(config, name)):
                raise ValueError(f"--{name.replace('_', '-')} must be {wanted}, got {getattr(config, name)!r}.")
    if config.batch_size > min(config.memory_size, config.learning_starts):
        raise ValueError("--batch-size cannot exceed --memory-size or --learning-starts: lower it or raise them.")
    if config.learning_starts > config.memory_size:
        raise ValueError("--learning-starts cannot exceed --memory-size: lower the first or raise the second.")
    if config.train_every % config.num_envs:
        raise ValueError("--train-every must be a multiple of --num-envs, as all envs step together.")
    make_single_env(config.env_id).close()  # an env this DQN cannot drive is refused here


def make_single_env(env_id: str, render_mode: str | None = None, max_steps: int | None = None) -> gym.Env:
    """One Gymnasium env, refusing any that this DQN cannot drive (its observation must be a 1-D Box)."""
    try:
        env = gym.make(env_id, render_mode=render_mode, max_episode_steps=max_steps)
    except gym.error.DependencyNotInstalled as error:  # Box2D, for LunarLander: optional, not in requirements.txt
        if "box2d" in str(gym.spec(env_id).entry_point):  # the wheel Gymnasium 1.4 pins, for Python 3.11-3.13:
            raise ValueError(f"{env_id} needs Box2D, which the tutorial does not install: {BOX2D_INSTALL}") from None
        raise ValueError(f"{env_id} needs a package that is not installed ({error}).") from None
    except gym.error.Error as error:
        raise ValueError(f"unknown environment id {env_id!r} ({error}).") from None
    if len(env.observation_space.shape or ()) != 1 or not isinstance(env.action_space, gym.spaces.Discrete):
        env.close()
        raise ValueError(
            f"{env_id} has observations {env.observation_space} and actions {env.action_space}; this "
            "DQN needs a 1-D Box and Discrete actions."
        )
    return env


BOX2D_INSTALL = "pip install box2d==2.3.10"


# ---- Evaluation: greedy episodes on env seeds of their own, and the decision after each --------
# Training seeds its envs below 2**32 (new_run); the screen, the check and `play` each seed theirs inside a block
# of their own above it, so no two of them ever start an episode from the same seed, for any run seed.
SEED_BLOCKS = {"screen": 1, "check": 2, "play": 3}  # block b holds the seeds [b * 2**32, (b + 1) * 2**32)
PLAY_SEED = SEED_BLOCKS["play"] * 2**32


def eval_seed(seed: int, use: str) -> int:
    """The env seed that every screen (or every check) of run `seed` starts from, inside that use's block."""
    return SEED_BLOCKS[use] * 2**32 + int(np.random.SeedSequence([seed, SEED_BLOCKS[use]]).generate_state(1)[0] >> 1)


def evaluation_envs(env_id: str, count: int, max_steps=None, render_mode=None) -> gym.vector.VectorEnv:
    """`count` envs stepped as one: Gymnasium's NumPy version of the env where it has one (CartPole), else a loop."""
    if render_mode == "rgb_array":
        os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # draw off-screen: no display needed
    os.environ.setdefault("SDL_FRAMEBUFFER_ACCELERATION", "0")  # a window without OpenGL: its LLVM upsets TensorFlow
    limit = {} if max_steps is None else {"max_episode_steps": max_steps}
    return gym.make_vec(env_id, count, "sync" if render_mode == "human" else None, render_mode=render_mode, **limit)


def run_episodes(policy, envs: gym.vector.VectorEnv, seed: int, frames: list | None = None) -> list[float]:
    """One episode in each of `envs`, started from `seed`, played by `policy` (a batch of states -> actions).

    Returns the returns. With `frames` (envs made with render_mode="rgb_array"), the first episode's frames are
    appended to it. An env whose episode has ended steps on with the others, unseen."""
    states, _ = envs.reset(seed=seed)
    returns, running = np.zeros(envs.num_envs), np.ones(envs.num_envs, dtype=bool)
    frames is not None and frames.append(envs.render()[0])
    while running.any():
        states, rewards, terminated, truncated, _ = envs.step(policy(np.asarray(states, np.float32)))
        frames is not None and running[0] and frames.append(envs.render()[0])
        returns += rewards * running
        running &= ~(terminated | truncated)
    return returns.tolist()


@dataclasses.dataclass(frozen=True)
class Standing:
    """What a run's evaluations have decided so far; every checkpoint saves it."""

    best_screen: float = -math.inf  # the screen of the network in best.keras
    best_check: float = -math.inf  # its check, once a check has passed (-inf before)
    best_episode: int | None = None
    screened_at: int | None = None  # the env step of the first screen at the threshold
    solved_at: int | None = None  # the env step of the first passed check


class Verdict(NamedTuple):
    standing: Standing
    check: bool = False  # play the check, then ask again with its mean
    best: bool = False  # save the network as best.keras
    solved: bool = False  # this evaluation is the first passed check
    stop: bool = False  # end training


def judge(
    was: Standing,
    screen: float,
    check: float | None,
    threshold: float | None,
    step: int,
    episode: int,
    early_stop: bool,
) -> Verdict:
    """The decision after a screen (and, when one is due, its check), as a pure function of what it is given.

    At the threshold a screen asks for the check, over other seeds; a passed check is "solved". Before that, a
    higher screen than best.keras's makes the new best.keras; after it, only with a check at least as good."""
    at_threshold, solved_before = threshold is not None and screen >= threshold, was.solved_at is not None
    now = dataclasses.replace(was, screened_at=step) if at_threshold and was.screened_at is None else was
    if check is None and (at_threshold and not solved_before or solved_before and screen > was.best_screen):
        return Verdict(now, check=True)
    if at_threshold and not solved_before and check >= threshold:
        now = dataclasses.replace(now, best_screen=screen, best_check=check, best_episode=episode, solved_at=step)
        return Verdict(now, best=True, solved=True, stop=early_stop)
    if screen > was.best_screen and (not solved_before or check >= was.best_check):
        best_check = check if solved_before else -math.inf  # a check that failed is no bar to the next best
        now = dataclasses.replace(now, best_screen=screen, best_check=best_check, best_episode=episode)
        return Verdict(now, best=True)
    return Verdict(now)


# ---- A run's folders --------------------------------------------------------------------
# Each run has a folder in models/ and one of the same name in plots/, numbered as the SB3 zoo numbers its runs:
# CartPole-v1_1, CartPole-v1_2, ... (`--name` sets the part before the number). models/RUN holds the checkpoints,
# best.keras and run.json (where the run's plots folder is, which checkpoint is its latest); plots/RUN holds the CSV,
# the plot, TensorBoard's events and .owner (the models folder it belongs to). Where no folders are given, a fork
# goes beside its source run (the roots that hold that run, however its path was typed), a new run in ./models and
# ./plots. A run's folders are never made inside another run's.
OWNER = ".owner"


@dataclasses.dataclass
class RunPaths:
    models_dir: Path
    plots_dir: Path
    info: dict = dataclasses.field(default_factory=dict)  # run.json, as this command last read or wrote it
    name = property(lambda self: self.models_dir.name)
    best = property(lambda self: self.models_dir / "best.keras")
    log = property(lambda self: self.plots_dir / "training_log.csv")
    plot = property(lambda self: self.plots_dir / "rewards.png")

    def checkpoint(self, episode: int) -> Path:
        """models/RUN/episode_NNNN.keras, or episode_NNNN_2.keras (and so on) where that name is taken."""
        names = (f"episode_{episode:04d}{f'_{n}' if n > 1 else ''}.keras" for n in itertools.count(1))
        return next(p for p in map(self.models_dir.joinpath, names) if not (p.exists() or state_path(p).exists()))

    def write_run_file(self, **fields) -> None:
        self.info = self.info | fields
        text = json.dumps(self.info, indent=1) + "\n"
        atomic_write(self.models_dir / "run.json", lambda tmp: Path(tmp).write_text(text))


def read_run_file(folder: Path) -> dict:
    """A run folder's run.json; {} where there is none. One that is not a run's is refused in one line."""
    path = Path(folder) / "run.json"
    if not path.exists():
        return {}
    try:
        info = json.loads(path.read_text())
        fields = [info.get(key) for key in ("folder", "plots", "latest", "prefix")]
        if all(value is None or isinstance(value, str) for value in fields):
            return info
    except (OSError, ValueError, AttributeError):
        pass
    raise ValueError(f"{path} is damaged: resume from one of the run's checkpoints (a .keras file) instead.")


def owner(plots: Path) -> str | None:
    """The models folder a plots folder belongs to, as its .owner file says (None: it has none)."""
    with contextlib.suppress(OSError, UnicodeDecodeError):
        return (plots / OWNER).read_text().strip()
    return None


def inside_a_run(path: Path) -> Path | None:
    """The run folder (a models folder: run.json and .lock; a plots folder: .owner) that `path` is, or lies in."""
    real = Path(path).resolve()
    runs = (
        p
        for p in (real, *real.parents)
        if (p / "run.json").is_file() and (p / ".lock").exists() or (p / OWNER).exists()
    )
    return next(runs, None)


def lock(folder: Path):
    """Claim a run's folder for this command (the operating system frees it when the command ends, however it
    ends): the open lock file; None where the folder cannot be written. Refused while another command holds it."""
    try:
        run_lock = open(folder / ".lock", "a")
    except OSError:
        return None
    try:
        if os.name == "nt":
            import msvcrt

            msvcrt.locking(run_lock.fileno(), msvcrt.LK_NBLCK, 1)
        else:
            import fcntl

            fcntl.flock(run_lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return run_lock
    except OSError:
        run_lock.close()
        raise ValueError(
            f"{folder} is in use by another command that trains it now: wait for it to end, or resume "
            "into a new run with --name NAME."
        ) from None


def check_root(root: Path) -> None:
    """Refuse, before any folder is made, a root that is a broken link, a file, lies inside one, or in a run."""
    above = (root.absolute(), *root.absolute().parents)
    broken = next((p for p in above if p.is_symlink() and not p.exists()), None)
    found = next(folder for folder in above if folder.exists())
    run = inside_a_run(found)
    for wrong, why in [
        (broken, f"{broken} is a link to {broken and os.readlink(broken)}, which is not there (a disk not mounted?)"),
        (not found.is_dir(), f"{found} is a file, not a folder"),
        (run, f"it lies inside the run folder {run}, which holds only what its run writes"),
    ]:
        if wrong:
            raise ValueError(f"cannot make the run's folders in {root}: {why}.")


def make_run_folders(roots: tuple[Path, Path], prefix: str, info: dict) -> RunPaths:
    """Make PREFIX_N in both roots for the first N above every N that a folder in either, or an .owner, names: one
    mkdir each, which fails where the folder exists, so that no other run's files are ever written over. Then its
    run.json and .owner; refused in one line."""
    pattern, names = re.compile(re.escape(prefix) + r"_(\d+)"), []
    for root in roots:
        names += [
            name for p in (root.iterdir() if root.is_dir() else []) for name in (p.name, Path(owner(p) or "").name)
        ]
    taken = [int(m[1]) for name in names if (m := pattern.fullmatch(name))]  # by a folder, or a plots folder's .owner
    for number in itertools.count(max(taken, default=0) + 1):
        paths = RunPaths(roots[0] / f"{prefix}_{number}", roots[1] / f"{prefix}_{number}")
        made = []
        try:
            for folder in dict.fromkeys(p.resolve() for p in (paths.models_dir, paths.plots_dir)):  # one root twice
                folder.mkdir(parents=True)
                made.append(folder)
        except FileExistsError:  # a run started beside this one took N: N + 1
            remove_folders(made)
            continue
        except OSError as error:
            remove_folders(made)
            raise ValueError(
                f"cannot make the run's folders in {roots[0]} and {roots[1]} ({error.strerror})."
            ) from None
        place = {"folder": str(paths.models_dir.resolve()), "plots": str(paths.plots_dir.resolve())}
        try:
            paths.write_run_file(**place, prefix=prefix, latest=None, **info)
            (paths.plots_dir / OWNER).write_text(place["folder"])
        except OSError as error:
            remove_folders(made)
            raise ValueError(f"cannot make the run's folders in {roots[0]} ({error.strerror}).") from None
        return paths


OWN_FILES = re.compile(
    r"run\.json|\.owner|\.lock|training_log\.csv|rewards\.png|events\.out\.tfevents\..*|\..*\.tmp\..*"
)


def remove_folders(folders) -> None:
    """Remove a new run's folders where they hold only its bookkeeping: no checkpoint, no best.keras."""
    for folder in dict.fromkeys(Path(f).resolve() for f in folders):
        with contextlib.suppress(OSError):
            files = list(folder.iterdir())
            if all(OWN_FILES.fullmatch(p.name) and p.is_file() for p in files):
                for leftover in files:
                    leftover.unlink()
                folder.rmdir()


# ---- What a train command starts from and where it goes: decided once, before TensorFlow loads ----
@dataclasses.dataclass
class Plan:
    """A train command's run: a new one in `roots`, or a resume of `checkpoint`, in place (`paths` and `run_lock`
    set: its own run's folders, held) or as a fork, a new run (`note` says why)."""

    roots: tuple[Path, Path]
    prefix: str | None  # of the run's name, PREFIX_N (None: the env id)
    checkpoint: Checkpoint | None = None
    paths: RunPaths | None = None
    run_lock: object | None = None
    note: str | None = None


def plan_run(resume, models_dir=None, plots_dir=None, name: str | None = None) -> Plan:
    """Decide where a train command's run goes. A resume reads its run.json once (its lock taken first, so that
    the latest stays the latest) and its checkpoint once; it goes on in place where it names a run's latest at
    home (run.json names its folder), writable, with its plots folder its own and no other folders asked."""
    if name is not None and not re.fullmatch(r"[^\W_][\w.-]{0,79}", name):  # letters and digits of any script
        raise ValueError(f"--name {name!r} must be 1-80 letters, digits, '.', '_' or '-', the first a letter or digit.")
    given = (Path(models_dir or "models"), Path(plots_dir or "plots"))
    plan = Plan(given, name) if resume is None else resume_plan(Path(resume), models_dir, plots_dir, name, given)
    for root in plan.roots if plan.paths is None else ():  # where a new run would go: refused before TensorFlow
        check_root(root)
    return plan


def resume_plan(path: Path, models_dir, plots_dir, name, given) -> Plan:
    folder = (path if path.is_dir() else path.parent).resolve()
    try:  # a folder with no run.json is no run: nothing to lock, nothing written into it
        run_lock, busy = (lock(folder) if (folder / "run.json").exists() else None), None
    except ValueError as error:  # another command trains the run: a fork from an older checkpoint only reads it
        run_lock, busy = None, error
    plan = in_place_or_fork(path, folder, run_lock, busy, (models_dir, plots_dir, name), given)
    if run_lock is not None and plan.run_lock is None:
        run_lock.close()
    return plan


def in_place_or_fork(path: Path, folder: Path, run_lock, busy, asked, given) -> Plan:
    info = read_run_file(folder)
    checkpoint = find_checkpoint(path, info)
    home = info.get("folder") == str(folder)
    plots = Path(info["plots"]) if home and info.get("plots") else None
    reasons = [  # for a new run: the first that applies
        (not info, f"{folder} holds no run.json"),
        (not home, f"{folder} was copied or moved from {info.get('folder')}"),
        (plots is None, f"{folder / 'run.json'} names no plots folder"),
        (checkpoint.name != info.get("latest"), f"{checkpoint.name} is not where {folder.name} left off"),
        (any(asked), "as asked (--name, --models-dir or --plots-dir)"),
        (run_lock is None and busy is None, f"{folder} cannot be written"),
        (
            plots and plots.is_dir() and owner(plots) is None,
            f"{plots} has no {OWNER} file (to resume in place, write {folder} into {plots}{os.sep}{OWNER})",
        ),
        (plots and plots.is_dir() and owner(plots) not in (None, str(folder)), f"{plots} holds another run's files"),
    ]
    why = next((why for applies, why in reasons if applies), None)
    if why is None and busy:  # in place, but another command holds the run
        raise busy
    checkpoint = Checkpoint.read(checkpoint)  # read once, and only where the run's latest cannot move meanwhile
    if why is None:
        paths = RunPaths(Path(shorter(folder)), Path(shorter(plots)), info)
        return Plan((folder.parent, plots.parent), info["prefix"], checkpoint, paths, run_lock)
    models_dir, plots_dir, name = asked
    recorded = Path(info.get("plots") or "").parent if info.get("plots") else None
    beside = (folder.parent, recorded if recorded and recorded.is_dir() else folder.parent.parent / "plots")
    roots = (Path(models_dir) if models_dir else beside[0], Path(plots_dir) if plots_dir else beside[1])
    roots = tuple(Path(shorter(root)) for root in roots) if info else given
    prefix = name or info.get("prefix") or checkpoint.settings.env_id
    return Plan(roots, prefix, checkpoint, note=why)


def find_checkpoint(path: Path, info: dict | None = None, to_resume: bool = True) -> Path:
    """A checkpoint, or a run's folder: its latest checkpoint (run.json, `info`, names it) to resume, its best.keras
    to play."""
    path = Path(path)
    if path.name.endswith(".state.npz"):  # the state of NAME.keras: that checkpoint
        return path.with_name(path.name.removesuffix(".state.npz") + ".keras")
    if path.is_file() and path.suffix != ".keras":
        raise ValueError(f"{path} is not a checkpoint: give a .keras file, or a run's folder.")
    if not path.is_dir():
        return path
    if not to_resume:
        if not (path / "best.keras").is_file():
            raise ValueError(f"{path} is a folder with no best.keras in it: give a .keras file to play.")
        return path / "best.keras"
    latest = (read_run_file(path) if info is None else info).get("latest")
    if not latest:
        raise ValueError(
            f"{path} is not a run's folder with a checkpoint (its run.json names none): give a .keras file."
        )
    return path / latest


def open_run(plan: Plan, settings: Settings) -> tuple[RunPaths, object, LogState]:
    """The run's folders, held, and the log state it carries on from: a resume's own, or a new run's."""
    paths = plan.paths
    if paths is not None:  # in place: its plots folder there, its own, rid of a killed save's leftovers
        try:
            paths.plots_dir.mkdir(parents=True, exist_ok=True)
            (paths.plots_dir / OWNER).write_text(str(paths.models_dir.resolve()))
            for stale in [*paths.models_dir.glob(".*.tmp.*"), *paths.plots_dir.glob(".*.tmp.*")]:
                stale.unlink()
        except OSError as error:
            raise ValueError(f"cannot make the run's plots folder {paths.plots_dir} ({error.strerror}).") from None
        return paths, plan.run_lock, LogState.of(plan.checkpoint.record["log"])
    source = plan.checkpoint and str(plan.checkpoint.path.resolve())
    paths = make_run_folders(
        plan.roots, plan.prefix or settings.env_id, {"resumed_from": source, "settings": dataclasses.asdict(settings)}
    )
    run_lock = lock(paths.models_dir)
    if plan.checkpoint is None:
        return paths, run_lock, LogState(next_eval=settings.eval_every)
    saved = LogState.of(plan.checkpoint.record["log"])
    fresh = Standing(screened_at=saved.standing.screened_at, solved_at=saved.standing.solved_at)
    return paths, run_lock, dataclasses.replace(saved, checkpoints=[], standing=fresh)  # a new best.keras, checkpoints


# ---- The bookkeeping: CSV rows, evaluations, best.keras and checkpoints, progress bar, TensorBoard ----
LOG_FIELDS = "episode env_steps return length epsilon loss mean_q eval_return check_return wall_seconds".split()


@dataclasses.dataclass
class LogState:
    """What a run's log carries from one command to the next: every checkpoint saves it (as JSON)."""

    rows: list[dict] = dataclasses.field(default_factory=list)  # one per episode, and per evaluation after the last
    checkpoints: list[int] = dataclasses.field(default_factory=list)  # the episodes with a checkpoint, for the plot
    standing: Standing = Standing()
    next_eval: int = 0  # the env step of the next screen
    last_eval_step: int | None = None
    wall_seconds: float = 0.0
    env_steps: int = 0

    @classmethod
    def of(cls, saved: dict) -> LogState:
        return cls(**saved | {"standing": Standing(**saved["standing"])})


class RunLog(Bookkeeping):
    """Part 2's bookkeeping: what happens each time the training loop hands over finished episodes."""

    def __init__(self, config: Settings, paths: RunPaths, progress=True, tensorboard=False, saved: LogState = None):
        super().__init__()
        self.config, self.paths, self.tensorboard = config, paths, tensorboard
        self.threshold = gym.spec(config.env_id).reward_threshold  # 475 for CartPole-v1
        saved = saved or LogState(next_eval=config.eval_every)
        self.rows, self.checkpoints, self.standing = saved.rows, saved.checkpoints, saved.standing
        self.returns = [row["return"] for row in self.rows if row["episode"] != ""]
        self.next_eval, self.last_eval_step = saved.next_eval, saved.last_eval_step
        self.started = time.perf_counter() - saved.wall_seconds
        self.best_due = False  # best.keras is saved once the step's bookkeeping is done
        self.solved_stop = False  # a passed check ends training (early_stop)
        self.signal: int | None = None  # the signal that stopped training, if any
        self.save_error: SaveError | None = None  # a save that failed (a full disk): training stopped there
        self.envs = {}  # the screen's and the check's, made on first use
        bar = {"unit": "step", "dynamic_ncols": True, "file": ERR, "disable": not progress}
        self.bar = tqdm(total=last_step(config), initial=saved.env_steps, **bar)
        self.writer = tf.summary.create_file_writer(str(paths.plots_dir)) if tensorboard else None

    best_episode = property(lambda self: self.standing.best_episode)
    solved_step = property(lambda self: self.standing.solved_at)
    seconds = property(lambda self: time.perf_counter() - self.started)  # of this run, its resumes included
    stop = property(lambda self: self.solved_stop or bool(STOPS.caught))  # read by train after each step

    @property
    def last_checkpoint(self) -> Path | None:
        """The run's latest checkpoint, as its run.json names it."""
        latest = self.paths.info.get("latest")
        return latest and self.paths.models_dir / latest

    def state(self, run: Run) -> LogState:
        return LogState(
            self.rows, self.checkpoints, self.standing, self.next_eval, self.last_eval_step, self.seconds, run.env_steps
        )

    def say(self, line: str) -> None:
        self.bar.clear()
        say(line)
        self.bar.refresh()

    def episodes_finished(self, run: Run, returns: np.ndarray, lengths: np.ndarray, epsilon: float) -> None:
        first, seconds = run.episodes - len(returns) + 1, self.seconds
        super().episodes_finished(run, returns, lengths, epsilon)  # the returns, as Part 1 keeps them
        for episode, episode_return, length in zip(range(first, run.episodes + 1), returns, lengths):
            fields = {"episode": episode, "return": float(episode_return), "length": int(length)}
            self.rows.append(self.row(run, **fields, epsilon=round(epsilon, 4)))
        # One point per name and env step: the episodes that ended at it, the last update before it.
        self.scalars(
            run.env_steps,
            {
                "charts/episodic_return": np.mean(returns),
                "charts/episodic_length": np.mean(lengths),
                "charts/epsilon": epsilon,
                "charts/SPS": run.env_steps / seconds,
                "losses/td_loss": run.loss,
                "losses/mean_max_q": run.mean_q,
            },
        )
        self.bar.update(run.env_steps - self.bar.n)
        mean20 = f"{np.mean(self.returns[-20:]):.0f}"
        self.bar.set_postfix(episode=run.episodes, ret=f"{returns[-1]:.0f}", mean20=mean20, eps=f"{epsilon:.2f}")
        if run.env_steps >= self.next_eval:
            self.next_eval = (run.env_steps // self.config.eval_every + 1) * self.config.eval_every
            self.evaluate(run)
        # Saved last, once this step's bookkeeping is done, so that a checkpoint resumes exactly from here; best.keras
        # first: were the command killed between the two, the resume would repeat this step and save it again.
        self.save_best_if_due(run)
        if (first - 1) // self.config.checkpoint_every != run.episodes // self.config.checkpoint_every:
            self.save(run)

    def row(self, run: Run, **fields) -> dict:
        """A CSV row at this env step; one holding only an evaluation leaves the episode's fields empty."""
        loss, mean_q = ("" if math.isnan(v) else round(v, 5) for v in (run.loss, run.mean_q))
        seconds = round(self.seconds, 3)
        return (
            {name: "" for name in LOG_FIELDS}
            | fields
            | {"env_steps": run.env_steps, "loss": loss, "mean_q": mean_q, "wall_seconds": seconds}
        )

    def greedy_mean(self, run: Run, use: str) -> float:
        """The mean return of the greedy policy over the screen's (or the check's) episodes."""
        if use not in self.envs:
            count = self.config.eval_episodes if use == "screen" else self.config.confirm_episodes
            self.envs[use] = evaluation_envs(self.config.env_id, count)
        mean = float(np.mean(run_episodes(run.agent.greedy_actions, self.envs[use], eval_seed(self.config.seed, use))))
        self.scalars(run.env_steps, {f"eval/{use}_return": mean})
        return mean

    def evaluate(self, run: Run) -> None:
        """The screen, the check if judge asks for one, and what judge decides, on the row of this env step."""
        if not (self.rows and self.rows[-1]["env_steps"] == run.env_steps):
            self.rows.append(self.row(run))  # an evaluation after the last episode, at a budget's end
        row, self.last_eval_step, config, check = self.rows[-1], run.env_steps, self.config, None
        row["eval_return"] = screen = self.greedy_mean(run, "screen")
        args = (self.threshold, run.env_steps, run.episodes, config.early_stop)
        verdict = judge(self.standing, screen, None, *args)
        if verdict.check:
            row["check_return"] = check = self.greedy_mean(run, "check")
            verdict = judge(self.standing, screen, check, *args)
        where, of = f"at episode {run.episodes}, env step {run.env_steps}", f"{config.confirm_episodes} greedy episodes"
        if verdict.standing.screened_at != self.standing.screened_at:
            self.say(f"screen: greedy evaluation {screen:.1f} >= {self.threshold:g} {where}; checking over {of}")
        if check is not None and self.standing.solved_at is None and not verdict.solved:
            self.say(f"check over {of}: mean return {check:.1f}, training on")
        self.standing, self.best_due = verdict.standing, self.best_due or verdict.best
        self.solved_stop = self.solved_stop or verdict.stop
        if verdict.solved:
            self.say(
                f"solved: check over {of}: mean return {check:.1f} >= {self.threshold:g} {where}, "
                f"{self.seconds:.1f} s of training"
            )
            self.say(
                "stopping"
                if verdict.stop
                else f"training on with learning rate {config.solved_learning_rate:g}, "
                f"target tau {config.solved_target_tau:g}"
            )
            self.slow_down(run)

    def slow_down(self, run: Run) -> None:
        # A DQN that trains on at full speed tends to unlearn a policy that works: a solved
        # policy rests on tiny differences between the two actions' values, smaller than the
        # error of a full-size step. With smaller steps it survives far more often, not always.
        run.agent.optimizer.learning_rate.assign(self.config.solved_learning_rate)
        run.agent.tau.assign(self.config.solved_target_tau)

    def save(self, run: Run, plot: bool = False) -> None:
        """A checkpoint of the run as it is, the CSV (and the plot), then run.json naming it as the latest: a save
        cut short (a full disk) leaves the latest where it was, so that a resume repeats what it lost."""
        path = self.paths.checkpoint(run.episodes)
        self.checkpoints += [run.episodes] if run.episodes not in self.checkpoints else []
        save_checkpoint(path, run, self.state(run), self.tensorboard)
        write_log(self.paths.log, self.rows)
        if plot:
            figure = plot_rewards(self.rows, self.threshold, self.checkpoints, self.best_episode)
            atomic_write(self.paths.plot, figure.savefig)
        self.paths.write_run_file(latest=path.name)

    def save_best_if_due(self, run: Run) -> None:
        if self.best_due:
            save_checkpoint(self.paths.best, run, self.state(run), self.tensorboard)
            self.best_due = False

    def scalars(self, step: int, values: dict[str, float]) -> None:
        """TensorBoard scalars against env steps, named as CleanRL names them (the losses: the last update's)."""
        if self.writer is not None:
            with self.writer.as_default(step=step):
                for name, value in values.items():
                    tf.summary.scalar(name, value)

    def finish(self, run: Run) -> None:
        """After the loop: an evaluation if the run ended on its budget, the last checkpoint, CSV, plot."""
        if self.signal is None and self.last_eval_step != run.env_steps:
            self.evaluate(run)  # every run that ends on its budget ends with an evaluation of its last network
        self.save_best_if_due(run)
        self.save(run, plot=True)
        if self.signal is None:  # the run reached its end: the bar ends full
            self.bar.update(run.env_steps - self.bar.n)
            self.bar.total = self.bar.n

    def close(self) -> None:
        self.bar.close()
        for envs in self.envs.values():
            envs.close()
        if self.writer is not None:
            self.writer.flush()


def last_step(config: Settings) -> int:
    """The env step a run ends at on its step budget: total_steps rounded up to a multiple of num_envs."""
    return -(-config.total_steps // config.num_envs) * config.num_envs


def train_and_save(
    config, models_dir=None, plots_dir=None, resume=None, progress=True, tensorboard=None, name=None, plan=None
) -> RunLog:
    """Train with Part 2's bookkeeping (config: Settings), into a run of its own: checkpoints, best.keras, the CSV
    log, the plot.

    A new run goes to MODELS_DIR/NAME_N and PLOTS_DIR/NAME_N (models, plots, the env id by default). A resume
    (`resume`: a checkpoint or a run's folder) goes on in its own run's folders from that run's latest checkpoint;
    from any other, it is a new run. All is checked before any folder is made. A save that fails (a full disk)
    stops training: see log.save_error. `plan`: where the command line decided the run goes (plan_run)."""
    if plan is None:  # imported: the command line checks its settings before TensorFlow loads, and plans the run
        check_settings(config)
        plan = plan_run(resume, models_dir, plots_dir, name)
    installed = STOPS.install()  # imported (the notebook): Ctrl-C ends training after its step, saved, here too
    paths, run_lock, log = None, plan.run_lock, None
    try:
        tensorboard = check_train(config, plan.checkpoint, tensorboard)
        paths, run_lock, saved = open_run(plan, config)
        log = RunLog(config, paths, progress, tensorboard, saved)
        if plan.checkpoint is not None:
            new = f"note: {plan.note}, so this resume is a new run, {shorter(paths.models_dir)} (its source unchanged)"
            log.say(new if plan.note else f"resuming {paths.name} at {plan.checkpoint.path.name}")
        run_to_its_end(config, plan.checkpoint, log)
    except SaveError as error:  # a full disk, a folder made read-only or replaced by a file
        if log is None:
            raise ValueError(f"cannot write {error.filename} ({error.strerror}).") from None
        log.save_error = error
    finally:
        if log is not None:
            log.close()
        if paths is not None and (log is None or log.last_checkpoint is None) and plan.paths is None:
            remove_folders([paths.models_dir, paths.plots_dir])  # a new run that saved nothing leaves nothing
        if run_lock is not None:
            run_lock.close()
        if installed:
            STOPS.restore()
    return log


def check_train(config: Settings, checkpoint: Checkpoint | None, tensorboard) -> bool:
    """Refuse, before any folder is made, what this resume cannot do; whether the run writes TensorBoard's events."""
    if checkpoint is not None:
        checkpoint.load_weights()  # a damaged model, or one from another moment than its state, is refused here
        check_resume(config, checkpoint)
        tensorboard = checkpoint.record["tensorboard"] if tensorboard is None else tensorboard
    if tensorboard and importlib.util.find_spec("tensorboard") is None:
        raise ValueError("--tensorboard needs the tensorboard package: pip install tensorboard.")
    return bool(tensorboard)


def run_to_its_end(config: Settings, checkpoint: Checkpoint | None, log: RunLog) -> None:
    """Train until the budget, the early stop or a signal, then save whatever comes: the checkpoint, CSV, plot."""
    run = new_run(config)
    if checkpoint is not None:
        resume_run(run, log, checkpoint)
    train(run, log)
    ended = run.env_steps >= config.total_steps or run.episodes >= config.episodes
    if STOPS.caught and not (ended or log.solved_stop):  # one after the last step changes nothing
        log.signal = STOPS.caught[0]
    log.finish(run)
    run.envs.close()


def check_resume(config: Settings, checkpoint: Checkpoint) -> None:
    """Refuse, before anything is written, a resume that cannot go on with these settings."""
    record = checkpoint.record
    name, saved, steps, episodes = checkpoint.path.name, record["config"], record["env_steps"], record["episodes"]
    for field, had in (("env_id", saved["env_id"]), ("hidden_units", tuple(saved["hidden_units"]))):
        if getattr(config, field) != had:
            raise ValueError(
                f"--{field.replace('_', '-')} gives {getattr(config, field)}, but {name}'s network was "
                f"made for {had}: drop the flag to resume it, or train a new run."
            )
    if steps % config.num_envs:  # train_every counts in steps of all envs together
        raise ValueError(f"--num-envs {config.num_envs} does not fit {name}: its {steps} env steps are not a multiple.")
    if record["log"]["standing"]["solved_at"] is not None and config.early_stop:
        raise ValueError(
            f"{name} comes from a run that passed its check and so stops there; pass --no-early-stop "
            "to train it on with the solved_* step sizes."
        )
    at_end = steps == last_step(config) or episodes == config.episodes
    if steps > last_step(config) or episodes > config.episodes or at_end and record["log"]["last_eval_step"] == steps:
        raise ValueError(
            f"{name} is at episode {episodes}, env step {steps}: at or past the budget; raise "
            "--episodes or --total-steps to train on."
        )


# ---- Saving and resuming ------------------------------------------------------------------
# Every file is written to a temporary name in its folder and then renamed over the target, so an interrupted
# save never leaves a half-written file. A checkpoint is NAME.keras (the Q-network, plain Keras) and
# NAME.state.npz beside it: arrays and one JSON record, never pickle, holding everything the next step depends on.
class SaveError(OSError):
    """A file this command could not write (a full disk, a folder made read-only): the only failure of a save."""


def atomic_write(path: Path, write) -> None:
    """Call write(temporary_path), then move the result to `path` in one step (os.replace)."""
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")  # the same suffix: Keras checks it
    try:
        write(str(tmp))
        os.replace(tmp, path)
    except BaseException as error:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
        if isinstance(error, OSError):  # it names the file being written, not its temporary name
            raise SaveError(error.errno, error.strerror, str(path)) from None
        raise


def state_path(checkpoint: Path) -> Path:
    return checkpoint.with_suffix(".state.npz")


CHECKPOINT_FORMAT = 2  # what a state file holds, as save_checkpoint writes it; 1: before this number was written


def weights_digest(weights: list[np.ndarray]) -> str:
    """The SHA-256 of a network's weights: a state file names the .keras file saved with it by this digest."""
    return hashlib.sha256(b"".join(np.ascontiguousarray(w).tobytes() for w in weights)).hexdigest()


@dataclasses.dataclass
class Checkpoint:
    """A checkpoint to resume, read and checked once: NAME.keras, and the arrays and record of its state file."""

    path: Path
    arrays: dict[str, np.ndarray]
    record: dict

    @classmethod
    def read(cls, path: str | os.PathLike) -> Checkpoint:
        return cls(Path(path), *read_state(Path(path)))

    @property
    def settings(self) -> Settings:
        saved = self.record["config"]
        return Settings(**saved | {"hidden_units": tuple(saved["hidden_units"])})

    def load_weights(self) -> None:
        """The Q-network's weights (TensorFlow loaded), refused where they are not those its state was saved with."""
        weights = load_q_network(self.path).get_weights()
        if weights_digest(weights) != self.record["q_digest"]:
            raise ValueError(
                f"{self.path} and {state_path(self.path).name} were saved at different moments (a save "
                "cut short): resume from another checkpoint of the run."
            )
        self.arrays["q_network"] = weights


# What a state file holds, declared once: save_checkpoint writes these and resume_run reads them back. The Q-network
# is the .keras file; these variables are arrays named NAME_i.
VARIABLES = {
    "target": lambda agent: agent.target_network.weights,
    "optimizer": lambda agent: agent.optimizer.variables,
}
COUNTERS = ("env_steps", "episodes", "loss", "mean_q")  # Run's fields, in the record
STREAMS = {"exploration_rng": lambda run: run.rng, "replay_rng": lambda run: run.memory.rng}  # their states too
MEMORY_DTYPES = (np.float32, np.int32, np.float32, np.float32, bool)  # memory_FIELD per Transition field


def save_checkpoint(path: Path, run: Run, log_state: LogState, tensorboard: bool) -> None:
    """Write `path` and its resume state beside it (the state first: a .keras file is whole only with its state)."""
    agent, memory = run.agent, run.memory
    arrays = {f"{k}_{i}": v.numpy() for k, of in VARIABLES.items() for i, v in enumerate(of(agent))}
    columns = zip(*memory.transitions) if memory.transitions else [[]] * 5
    arrays |= {f"memory_{name}": np.array(c, d) for name, c, d in zip(Transition._fields, columns, MEMORY_DTYPES)}
    record = {
        "config": dataclasses.asdict(run.config),
        "tensorboard": tensorboard,
        **{name: getattr(run, name) for name in COUNTERS},
        "log": dataclasses.asdict(log_state),
        **{name: of(run).bit_generator.state for name, of in STREAMS.items()},
        "envs": episodes_in_progress(run),
        "format": CHECKPOINT_FORMAT,
        "q_digest": weights_digest(agent.q_network.get_weights()),
    }
    arrays |= {"observations": run.states, "record": np.array(json.dumps(record))}
    atomic_write(state_path(path), lambda tmp: np.savez(tmp, **arrays))  # tmp ends in .npz: kept as it is
    try:
        atomic_write(path, agent.q_network.save)
    except SaveError:
        state_path(path).unlink(missing_ok=True)  # a state without its model is no checkpoint
        raise


def episodes_in_progress(run: Run) -> list[dict] | None:
    """Each env's episode in progress: classic-control envs keep their physics in `.state` (Box2D's keep it
    elsewhere, and their episodes restart on resume), its random stream, and the return and length so far."""
    envs = run.envs.unwrapped.envs
    episodes = [
        {
            "state": env.unwrapped.state.tolist(),
            "rng": env.unwrapped.np_random.bit_generator.state,
            "return": float(run.envs.episode_returns[i]),
            "length": int(run.envs.episode_lengths[i]),
        }
        for i, env in enumerate(envs)
        if isinstance(getattr(env.unwrapped, "state", None), np.ndarray)
    ]
    return episodes if len(episodes) == len(envs) else None


def read_state(checkpoint: Path) -> tuple[dict[str, np.ndarray], dict]:
    """The arrays and the JSON record saved beside a checkpoint, refused where another version wrote them."""
    sidecar = state_path(checkpoint)
    if not checkpoint.is_file():
        raise ValueError(f"checkpoint {checkpoint} does not exist.")
    if not sidecar.is_file():
        raise ValueError(f"{checkpoint} has no {sidecar.name} beside it, so it cannot be resumed (play can play it).")
    damaged = f"{sidecar} is damaged (a save cut short?): resume from another checkpoint of the run (a new run)."
    try:
        with np.load(sidecar, allow_pickle=False) as state:
            arrays = {name: state[name] for name in state.files}
        record = json.loads(str(arrays.pop("record")))
        version = record.get("format", 1)
    except Exception:
        raise ValueError(damaged) from None
    if version != CHECKPOINT_FORMAT:
        raise ValueError(
            f"{checkpoint} was saved by another version of this script (checkpoint format {version}, "
            f"this one reads {CHECKPOINT_FORMAT}): play can still play it, or train a new run."
        )
    try:
        LogState.of(record["log"])
        assert isinstance(record["q_digest"], str)
    except Exception:
        raise ValueError(damaged) from None
    return arrays, record


def resume_run(run: Run, log: RunLog, checkpoint: Checkpoint) -> None:
    """Load a checkpoint (checked by check_resume) into a fresh run: every weight, counter and random stream."""
    arrays, record, agent, snapshot = checkpoint.arrays, checkpoint.record, run.agent, checkpoint.record["envs"]
    try:
        agent.q_network.set_weights(arrays["q_network"])
        for k, of in VARIABLES.items():
            for i, variable in enumerate(of(agent)):
                variable.assign(arrays[f"{k}_{i}"])
        agent.optimizer.learning_rate.assign(run.config.learning_rate)  # the settings' (slow_down, below)
        for transition in zip(*(arrays[f"memory_{name}"] for name in Transition._fields)):
            run.memory.store(*transition)
        for name in COUNTERS:
            setattr(run, name, record[name])
        for name, of in STREAMS.items():
            of(run).bit_generator.state = record[name]
        envs = run.envs.unwrapped.envs
        for i, (env, saved) in enumerate(zip(envs, snapshot if snapshot and len(snapshot) == len(envs) else [])):
            env.unwrapped.state = np.array(saved["state"])
            env.unwrapped.np_random.bit_generator.state = saved["rng"]
            env._elapsed_steps = saved["length"]  # TimeLimit's count of the episode's steps: it has no public setter
            run.envs.episode_returns[i], run.envs.episode_lengths[i] = saved["return"], saved["length"]
            run.states = arrays["observations"].astype(run.states.dtype)
    except (KeyError, ValueError, TypeError):
        raise ValueError(f"cannot resume from {checkpoint.path}: its saved state does not fit this run.") from None
    if not (snapshot and len(snapshot) == len(run.envs.unwrapped.envs)):
        log.say(f"note: the episodes in progress at {checkpoint.path.name} could not be restored; they restart.")
    if log.solved_step is not None:
        log.slow_down(run)
        log.say(
            f"note: this run passed its check at env step {log.solved_step}, so it trains on with learning rate "
            f"{run.config.solved_learning_rate:g} and target tau {run.config.solved_target_tau:g} (the solved_* "
            "settings; learning_rate and target_tau apply before a check)"
        )


def load_q_network(path: str | os.PathLike, envs: gym.vector.VectorEnv | None = None) -> keras.Model:
    """Load a .keras Q-network safely (no embedded code runs) and check that it fits `envs`."""
    if not Path(path).is_file():
        raise ValueError(f"checkpoint {path} does not exist.")
    try:
        model = keras.models.load_model(path, compile=False, safe_mode=True)
    except Exception as error:
        if "safe_mode" in str(error):
            raise ValueError(f"{path} carries code (a Lambda layer); refusing to run it.") from None
        raise ValueError(f"{path} is not a loadable Keras model file (.keras).") from None
    if envs is not None:
        shapes = model.input_shape[1:], model.output_shape[1:]
        needed = envs.single_observation_space.shape, (int(envs.single_action_space.n),)
        if shapes != needed:
            raise ValueError(
                f"{path} maps {shapes[0]} to {shapes[1]}, but {envs.spec.id} needs {needed[0]} to {needed[1]}."
            )
    return model


# ---- The log and the plot -----------------------------------------------------------------
def write_log(path: Path, rows: list[dict]) -> None:
    def write(tmp):
        with open(tmp, "w", newline="") as f:
            writer = csv.DictWriter(f, LOG_FIELDS)
            writer.writeheader()
            writer.writerows(rows)

    atomic_write(path, write)


def plot_rewards(rows: list[dict], threshold: float | None, checkpoints: list[int], best_episode, x: str = "episode"):
    """The training curve: returns, rolling mean, greedy evaluations, threshold, checkpoints, best.keras."""
    from matplotlib.figure import Figure  # imported here: only needed once training is done

    episodes = [r for r in rows if r["episode"] != ""]  # not an evaluation's row of its own
    xs, returns, window = [r[x] for r in episodes], np.array([r["return"] for r in episodes], dtype=float), 20
    rolling = [returns[max(0, i - window + 1) : i + 1].mean() for i in range(len(returns))]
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
        ax.plot(*zip(*[e[:2] for e in evals]), "o-", color="tab:orange", ms=4, lw=1, label="greedy evaluation (mean)")
    if threshold is not None:
        ax.axhline(threshold, color="tab:green", ls="--", lw=1, label=f"solved ({threshold:g})")
    marks = [r[x] for r in episodes if r["episode"] in set(checkpoints)]
    if marks:
        ax.plot(marks, np.full(len(marks), ax.get_ylim()[0]), "|", color="gray", ms=12, label="checkpoint")
    best = sorted((e for e in evals if e[2] == best_episode), key=lambda e: e[1])  # the best one at that count
    if best:
        ax.plot(best[-1][0], best[-1][1], "*", color="tab:red", ms=16, label=f"best.keras (episode {best_episode})")
    if x == "episode" and len(xs) > 1:  # env steps along the top: the screens' clock (one each eval_every)
        steps = [r["env_steps"] for r in episodes]
        unit = 10 ** len(str(steps[-1] // 3))  # 16,312 env steps: labels every 5,000, ticks every 1,000
        major, minor = np.arange(0, steps[-1] + 1, unit // 2), np.arange(0, steps[-1] + 1, unit // 10)
        top = ax.secondary_xaxis("top")  # the episode axis again, ticked where those env steps were reached
        top.set_xticks(np.interp(major, steps, xs), labels=[f"{m:,}" for m in major])
        top.set_xticks(np.interp(minor, steps, xs), minor=True)
        top.set_xlabel("env steps")
    ax.set(xlabel=x.replace("_", " "), ylabel="return", title="DQN training")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    return fig


# ---- Playing a checkpoint: headless, into a GIF, or in a window -----------------------------
def check_play(episodes: int, seed: int, max_steps: int | None, gif: str | None, human: bool) -> None:
    """Refuse, in one sentence, what play cannot do."""
    gif_refused = gif is not None and gif_refusal(gif)
    for wrong, why in [
        (human and gif, "give --human or --gif, not both."),
        (
            human and not window_opens(),
            f"--human needs a display and none could be opened ({display()}): play headless, or write an "
            "animation with --gif PATH.",
        ),
        (episodes <= 0, f"--episodes must be a positive whole number, got {episodes}."),
        (max_steps is not None and max_steps <= 0, f"--max-steps must be a positive whole number, got {max_steps}."),
        (seed < 0, f"--seed must be a whole number of at least 0, got {seed}."),
        (gif_refused, gif_refused),
    ]:
        if wrong:
            raise ValueError(why)


def gif_refusal(gif: str) -> str | None:
    """Why --gif GIF cannot be written, if it cannot: it may only be a new file, or a GIF (by its first bytes) to
    replace, never a device, a FIFO or a folder, and never in a run's folders."""
    path, start = Path(gif), b""
    with contextlib.suppress(OSError):
        if path.is_file():
            with open(path, "rb") as file:
                start = file.read(6)
    for wrong, why in [
        (not gif, "must name a file, such as plots/agent.gif"),
        (path.exists() and not path.is_file(), "is not a plain file (a folder, a device or a FIFO): name a file"),
        (path.is_file() and start not in (b"GIF87a", b"GIF89a"), "is a file that is not a GIF: name a new file"),
        (not path.resolve().parent.is_dir(), "must name a file in a folder that exists, such as plots/agent.gif"),
        (inside_a_run(path.resolve().parent), "lies in a run's folder, which holds only what its run writes"),
    ]:
        if wrong:
            return f"--gif {gif or repr(gif)} {why}."
    return None


def display() -> str:
    where = [f"{name}={os.environ[name]}" for name in ("DISPLAY", "WAYLAND_DISPLAY") if os.environ.get(name)]
    return ", ".join(where) or "DISPLAY is not set"


def window_opens() -> bool:
    """Whether pygame, which draws Gymnasium's windows, opens a real one: where it cannot, it draws offscreen."""
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    with quiet_stderr():  # SDL's notes on each video driver it tries
        import pygame

        try:
            pygame.display.init()
            return pygame.display.get_driver() not in ("offscreen", "dummy")
        except pygame.error:
            return False
        finally:
            pygame.display.quit()


def play(
    checkpoint: str | None,
    env_id: str | None = None,
    episodes: int = 10,
    seed: int = PLAY_SEED,
    max_steps: int | None = None,
    gif: str | None = None,
    human: bool = False,
    echo=say,
) -> list[float]:
    """Replay a checkpoint (or the random agent with checkpoint=None) with its greedy policy.

    Headless by default, every episode side by side; `human` shows them one after another in a window, in real
    time. Without `env_id`, the env the checkpoint was trained on (read from its state), else CartPole-v1."""
    check_play(episodes, seed, max_steps, gif, human)
    load_tensorflow()  # where the command line has not yet
    with contextlib.suppress(ValueError):  # a model file alone has no state to say which env
        env_id = env_id or checkpoint and read_state(Path(checkpoint))[1]["config"]["env_id"]
    env_id = env_id or "CartPole-v1"
    make_single_env(env_id).close()  # refuses an env this DQN cannot drive
    envs = evaluation_envs(env_id, 1 if human else episodes, max_steps, "human" if human else gif and "rgb_array")
    rng, n = np.random.default_rng(seed), envs.single_action_space.n  # the random agent's, where no checkpoint
    policy = greedy_policy(load_q_network(checkpoint, envs)) if checkpoint else lambda s: rng.integers(n, size=len(s))
    frames = [] if gif else None
    if human:  # one window, one episode after another
        returns = [run_episodes(policy, envs, seed + i)[0] for i in range(episodes)]
    else:
        returns = run_episodes(policy, envs, seed, frames)
    envs.close()
    for i, episode_return in enumerate(returns, 1):
        echo(f"episode {i}: return {episode_return:g}")
    echo(f"mean return {np.mean(returns):.1f} over {episodes} episodes (seed {seed})")
    if gif:
        write_gif(Path(gif), frames, envs.metadata.get("render_fps", 50))
        echo(f"wrote {gif}: the first episode, {len(frames) - 1} steps")
    return returns


def write_gif(path: Path, frames: list[np.ndarray], fps: float) -> None:
    """Every second frame at half size, in real time."""
    from PIL import Image  # Pillow comes with matplotlib

    images = [Image.fromarray(frame) for frame in frames[::2]]
    images = [image.resize((image.width // 2, image.height // 2)) for image in images]
    options = {"format": "GIF", "save_all": True, "append_images": images[1:], "duration": 2000 / fps, "loop": 0}
    atomic_write(path, lambda tmp: images[0].save(tmp, **options))


# ---- The command line: every Settings field is a flag of the same name, read before TensorFlow loads ----
def field_docs(cls) -> dict[str, str]:
    """The docstring under each dataclass field, read from the source (used as --help text)."""
    docs = {}
    for klass in reversed(cls.__mro__[:-1]):
        body = ast.parse(inspect.getsource(klass)).body[0].body
        docs |= {
            a.target.id: b.value.value
            for a, b in zip(body, body[1:])
            if isinstance(a, ast.AnnAssign) and isinstance(b, ast.Expr) and isinstance(b.value, ast.Constant)
        }
    return docs


class Parser(argparse.ArgumentParser):
    """argparse, telling a mistake in two lines (what is wrong, then where help is) instead of the usage."""

    def error(self, message: str):
        self.exit(2, f"error: {message}\nsee: python {self.prog} --help\n")


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(description="Deep Q-learning on CartPole-v1 with TensorFlow/Keras.")
    commands = parser.add_subparsers(dest="command", required=True)
    add_train_command(commands)
    p = commands.add_parser("play", help="replay a checkpoint with its greedy policy (headless, or --human)")
    p.add_argument("checkpoint", nargs="?", help="a .keras file, e.g. models/cartpole_dqn.keras, or a run's folder")
    p.add_argument("--random", action="store_true", help="play the random agent instead")
    p.add_argument("--env", help="environment id (default: the one the checkpoint was trained on, else CartPole-v1)")
    p.add_argument("--episodes", type=int, default=10, help="episodes to play (default: 10)")
    p.add_argument("--seed", type=int, default=PLAY_SEED, help="the episodes' seed (default: one no training uses)")
    p.add_argument("--max-steps", type=int, help="episode step limit, e.g. 5000 to lift CartPole's 500")
    p.add_argument("--gif", metavar="PATH", help="write an animation of the first episode")
    p.add_argument("--human", action="store_true", help="watch the episodes in a window (needs a display)")
    return parser


def add_train_command(commands) -> None:
    """The train command's own flags, then one flag for each Settings field, its docstring its help."""
    t = commands.add_parser(
        "train",
        help="train a DQN",
        description=(
            "Train a DQN. Each run gets folders of its own, MODELS_DIR/NAME_N and PLOTS_DIR/NAME_N (N counts up from "
            "1): checkpoints episode_NNNN.keras and best.keras (the best greedy evaluation so far) in the first, the "
            "log training_log.csv and the plot rewards.png in the second."
        ),
    )
    t.add_argument(
        "--preset", choices=sorted(PRESETS), help="starting hyperparameters: ours (default) or the article's (article)"
    )
    t.add_argument("--models-dir", help="where the runs' checkpoint folders go (default: models)")
    t.add_argument("--plots-dir", help="where the runs' log and plot folders go (default: plots)")
    t.add_argument("--name", help="the run's name, before its number (default: the env id, as in CartPole-v1_1)")
    t.add_argument(
        "--resume",
        metavar="CHECKPOINT",
        help="continue a run exactly where a checkpoint left it (weights, target network, optimizer, "
        "replay memory, random streams, episodes in progress, the CSV); a run's folder means its "
        "latest checkpoint, which goes on in the run's own folders. From any other checkpoint, or "
        "with --name/--models-dir/--plots-dir, it is a new run (beside its source, unless those "
        "flags say where). Its saved settings apply, flags given override them",
    )
    t.add_argument(
        "--tensorboard",
        action=argparse.BooleanOptionalAction,
        help="also write TensorBoard scalars into the run's plots folder (see: tensorboard --logdir plots)",
    )
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    docs, defaults = field_docs(Settings), Settings()
    for f in dataclasses.fields(Settings):
        names = [f"--{f.name.replace('_', '-')}"] + (["--env"] if f.name == "env_id" else [])
        kind = {"type": {"int": int, "float": float, "str": str}.get(f.type)}  # a bool: --x and --no-x
        kind = {"action": argparse.BooleanOptionalAction} if f.type == "bool" else kind
        kind = {"type": int, "nargs": "*", "metavar": "N"} if f.name == "hidden_units" else kind  # none: a linear Q
        help_text = f"{docs[f.name].rstrip('.')} (default: {getattr(defaults, f.name)})".replace("%", "%%")
        t.add_argument(*names, **kind, dest=f.name, help=help_text)


def config_from_args(args, checkpoint: Checkpoint | None = None) -> Settings:
    """The settings of a train command: its preset's, or those its checkpoint was trained with, then its flags."""
    if args.resume and args.preset:
        raise ValueError(
            "--preset does not go with --resume: a resume trains on with its run's settings (flags "
            "given override them)."
        )
    base = checkpoint.settings if checkpoint else PRESETS[args.preset or "default"]
    given = {f.name: getattr(args, f.name) for f in dataclasses.fields(Settings) if getattr(args, f.name) is not None}
    if args.hidden_units is not None:  # none at all: a linear Q
        given["hidden_units"] = tuple(args.hidden_units)
    return dataclasses.replace(base, **given)


def shorter(path) -> str:
    """`path` relative to this folder where that is shorter (and still names a folder), else as it is."""
    with contextlib.suppress(ValueError):  # on Windows, a path on another drive has no relative form
        relative = os.path.relpath(path)
        return relative if len(relative) < len(str(path)) and os.sep in relative else str(path)
    return str(path)


def command_line(*words) -> str:
    """A command to paste, quoted for the shell of this system (cmd.exe's rules on Windows)."""
    return subprocess.list2cmdline(map(str, words)) if os.name == "nt" else shlex.join(map(str, words))


@contextlib.contextmanager
def quiet_stderr():
    """What C and C++ libraries print to stderr while they load goes nowhere."""
    try:
        stderr, devnull = os.dup(2), os.open(os.devnull, os.O_WRONLY)
    except OSError:  # stderr closed: nothing to quiet
        yield
        return
    os.dup2(devnull, 2)
    try:
        yield
    finally:
        os.dup2(stderr, 2)
        os.close(stderr)
        os.close(devnull)


def load_tensorflow() -> None:
    """Import TensorFlow (seconds) without the C++ notes it prints as it loads, whatever TF_CPP_MIN_LOG_LEVEL says.

    XLA's compiled code is kept on disk, so that only a machine's first run compiles (2-3 s of each command): an
    entry is loaded only for the same graph. DQN_XLA_CACHE=DIR keeps it in DIR, =off nowhere."""
    global tf, keras, layers
    version, flags = importlib.metadata.version("tensorflow"), os.environ.get("TF_XLA_FLAGS", "")
    cache = os.environ.get("DQN_XLA_CACHE") or str(
        Path.home() / ".cache" / "dqn_cartpole" / f"xla-tensorflow-{version}"
    )
    with contextlib.suppress(OSError):  # a folder that cannot be written would fail the first compiled call
        if cache != "off" and "persistent_cache" not in flags and not Path(cache).mkdir(parents=True, exist_ok=True):
            if os.access(cache, os.W_OK):
                os.environ["TF_XLA_FLAGS"] = f"{flags} --tf_xla_persistent_cache_directory={cache}".strip()
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    with quiet_stderr():
        import keras
        import tensorflow as tf
        from keras import layers
    with contextlib.suppress(RuntimeError):  # fixed already where TensorFlow ran an op before this
        tf.config.threading.set_intra_op_parallelism_threads(1)  # one thread per pool: the network is tiny,
        tf.config.threading.set_inter_op_parallelism_threads(1)  # and a run repeats bit for bit


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    OUT.dead = ERR.dead = False
    try:
        if STOPS.caught:  # a signal while the file loaded: nothing started, nothing to save
            raise KeyboardInterrupt
        args = build_parser().parse_args(argv)
        if args.command == "play":
            return play_command(args)
        log = train_command(args)
    except ValueError as error:
        say(f"error: {error}", ERR)
        return 2
    except KeyboardInterrupt:  # a signal while playing or starting up: nothing to save
        return 128 + (STOPS.caught or [signal.SIGINT])[0]
    return last_lines(args, argv, log)


def play_command(args) -> int:
    if args.random == (args.checkpoint is not None):
        raise ValueError("give either a CHECKPOINT to play or --random, not both or neither.")
    checkpoint = args.checkpoint and find_checkpoint(args.checkpoint, to_resume=False)
    STOPS.raising = True  # nothing to save: a signal ends the command at once
    try:
        play(checkpoint, args.env, args.episodes, args.seed, args.max_steps, args.gif, args.human)
    except SaveError as error:  # the GIF: a full disk, a folder that cannot be written
        say(f"error: could not write {error.filename} ({error.strerror}).", ERR)
        return 1
    finally:
        STOPS.raising = False
    return 0


def train_command(args) -> RunLog:
    """Train: where the run goes decided once (its lock, run.json and checkpoint read), the settings, TensorFlow."""
    if args.resume == "":
        raise ValueError("--resume needs a checkpoint (a .keras file) or a run's folder, got ''.")
    plan = plan_run(args.resume, args.models_dir, args.plots_dir, args.name)
    try:
        config = config_from_args(args, plan.checkpoint)
        check_settings(config)
        load_tensorflow()
        if STOPS.caught:  # while TensorFlow loaded: no folder made yet
            raise KeyboardInterrupt
        return train_and_save(config, progress=not args.quiet, tensorboard=args.tensorboard, plan=plan)
    finally:
        if plan.run_lock is not None:
            plan.run_lock.close()


def last_lines(args, argv: list[str], log: RunLog) -> int:
    """Print how the run ended; where it stopped early, the command that goes on: `--resume RUN` where the run has
    a latest checkpoint (its run.json says where to go on, whatever this command printed), else this command again."""
    latest = log.paths.info.get("latest")
    folder = shorter(log.paths.models_dir)
    folder = os.path.join(".", folder) if folder.startswith("-") else folder  # not to be read as a flag
    words = ["train", *(["--quiet"] if args.quiet else []), "--resume", folder] if latest else argv
    again = f"continue with: {command_line(shorter(sys.executable), sys.argv[0], *words)}"
    if log.save_error is not None:
        kept = f"the run's last good checkpoint is {log.last_checkpoint}" if latest else "it saved no checkpoint"
        say(f"error: could not write {log.save_error.filename} ({log.save_error.strerror}); {kept}", ERR)
        say(again)
        return 1
    if log.signal is not None:
        saved = f"saved {log.paths.models_dir / latest}, {log.paths.log} and {log.paths.plot}"
        say(f"stopped by {signal.Signals(log.signal).name}: {saved}")
        say(again)
        return 128 + log.signal
    best = f"best greedy evaluation {log.standing.best_screen:.1f} at episode {log.best_episode}"
    say(f"done: {log.paths.name}, {len(log.returns)} episodes; {best} -> {log.paths.best}")
    say(f"log: {log.paths.log}  plot: {log.paths.plot}")
    return 0


if __name__ == "__main__":
    status = main()
    for number in STOP_SIGNALS:  # all is saved and said: ignored as the interpreter exits, which would otherwise
        signal.signal(number, signal.SIG_IGN)  # give them back their default (ending the process, with -2)
    sys.exit(status)
else:  # imported (the notebook, the tests): TensorFlow now
    load_tensorflow()
