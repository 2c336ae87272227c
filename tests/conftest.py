"""Shared helpers: the repository on sys.path, the command line run as a user runs it, and a scripted env."""

import hashlib
import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "dqn_cartpole.py"
SHIPPED = ROOT / "models" / "cartpole_dqn.keras"
sys.path.insert(0, str(ROOT))

# A training budget small enough for a subprocess test: a few seconds after start-up.
TINY = [
    "--total-steps", "1600", "--learning-starts", "256", "--checkpoint-every", "10",
    "--eval-every", "800", "--eval-episodes", "2", "--quiet",
]  # fmt: skip


def headless_env() -> dict:
    return {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}


def run_cli(*args: str, timeout: float = 300, cwd: Path | None = None) -> subprocess.CompletedProcess:
    """Run `python dqn_cartpole.py ARGS` headless (no display at all), capturing its output."""
    return subprocess.run(
        [sys.executable, str(SCRIPT), *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=headless_env(),
        cwd=cwd or ROOT,
    )


def hashes(*folders) -> dict:
    """Every file and folder under `folders`: a file by the SHA-256 of its bytes, a folder as None."""
    found = {}
    for folder in map(Path, folders):
        for path in sorted(Path(folder).rglob("*")):
            found[path] = hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else None
    return found


def main_lines(main, argv) -> tuple[int, list[str], list[str]]:
    """Run main(argv) in this process: its exit code and its stdout and stderr lines."""
    import contextlib
    import io

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(argv)
    return code, out.getvalue().strip().splitlines(), err.getvalue().strip().splitlines()


# ---- A scripted env: an env of Gymnasium's registry whose greedy evaluations return what a test says ----------
# Training episodes (env seeds below 2**32, then autoresets) last 10 steps of reward 1. An env reset from a seed in
# the screen's block (or the check's) plays a one-step episode whose reward is the next value of SCRIPT["screen"]
# (or SCRIPT["check"]), the same in every env of that evaluation, then DEFAULT once the list is used up. So a test
# decides every evaluation's outcome without touching the script under test: only the env is the test's.
class ScriptedEnv(gym.Env):
    SCRIPT: dict[str, list[float]] = {"screen": [], "check": []}
    DEFAULT = {"screen": 0.0, "check": 0.0}
    RUN_SEED = 0  # the run's --seed: which seed is the first env's of each evaluation
    observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = gym.spaces.Discrete(2)
    current = {"screen": 0.0, "check": 0.0}

    def __init__(self, render_mode=None):
        self.render_mode, self.use, self.t = render_mode, None, 0

    @classmethod
    def script(cls, seed=0, screen=(), check=(), default_screen=0.0, default_check=0.0):
        cls.RUN_SEED, cls.SCRIPT = seed, {"screen": list(screen), "check": list(check)}
        cls.DEFAULT = {"screen": default_screen, "check": default_check}

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        if seed is not None:
            import dqn_cartpole

            block = {1: "screen", 2: "check"}.get(seed // 2**32)
            self.use = block
            if block and seed == dqn_cartpole.eval_seed(self.RUN_SEED, block):  # the first env of an evaluation
                values = self.SCRIPT[block]
                ScriptedEnv.current[block] = values.pop(0) if values else self.DEFAULT[block]
        return np.zeros(2, np.float32), {}

    def step(self, action):
        self.t += 1
        obs = np.array([self.t / 10, action], np.float32)
        if self.use:
            return obs, float(ScriptedEnv.current[self.use]), True, False, {}
        return obs, 1.0, self.t >= 10, False, {}


gym.register("Scripted-v0", entry_point=ScriptedEnv, reward_threshold=475.0)
gym.register("ScriptedNoThreshold-v0", entry_point=ScriptedEnv)
