"""Shared helpers: the repository on sys.path, and the command line run as a user runs it."""

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "dqn_cartpole.py"
SHIPPED = ROOT / "models" / "cartpole_dqn.keras"
sys.path.insert(0, str(ROOT))

# A training budget small enough for a subprocess test: a few seconds after start-up.
TINY = [
    "--total-steps", "1600", "--learning-starts", "256", "--checkpoint-every", "10",
    "--eval-every", "800", "--eval-episodes", "2", "--quiet",
]  # fmt: skip


def run_cli(*args: str, timeout: float = 300, cwd: Path | None = None) -> subprocess.CompletedProcess:
    """Run `python dqn_cartpole.py ARGS` headless (no display at all), capturing its output."""
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    return subprocess.run(
        [sys.executable, str(SCRIPT), *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
        cwd=cwd or ROOT,
    )
