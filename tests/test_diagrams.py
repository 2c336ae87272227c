"""plots/diagrams.py draws the notebook's two pictures, and the data flow's numbers are the config's."""

import dataclasses
import importlib.util
import subprocess
import sys

import numpy as np
from conftest import ROOT, headless_env

import dqn_cartpole as dqn

DIAGRAMS = ROOT / "plots" / "diagrams.py"
PICTURES = ("cartpole.png", "data_flow.png")
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def load_diagrams():
    spec = importlib.util.spec_from_file_location("diagrams", DIAGRAMS)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_command_writes_both_pictures(tmp_path):
    done = subprocess.run(
        [sys.executable, str(DIAGRAMS), "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=300, env=headless_env(), cwd=ROOT,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    for name in PICTURES:
        data = (tmp_path / name).read_bytes()
        assert len(data) > len(PNG_SIGNATURE) and data.startswith(PNG_SIGNATURE)


def test_the_data_flow_numbers_come_from_the_config():
    data_flow_labels = load_diagrams().data_flow_labels
    defaults = "\n".join(data_flow_labels(dqn.Config()).values())
    assert "10,000" in defaults and "128" in defaults and "0.02" in defaults
    changed = "\n".join(data_flow_labels(dataclasses.replace(dqn.Config(), batch_size=64, target_tau=0.5)).values())
    assert "64" in changed and "0.5" in changed and "128" not in changed


def test_the_pictures_are_committed():
    for name in PICTURES:
        assert (ROOT / "plots" / name).is_file()


def test_the_reward_plots_env_steps_sit_above_the_episodes_that_reached_them():
    """§9 reads screens against the top axis: its ticks must be where the run passed those env steps."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    lengths = [10] * 50 + [300] * 50  # short episodes, then long ones: the axis is far from linear
    steps = np.cumsum(lengths)
    rows = [{"episode": e, "env_steps": int(s), "return": 1.0, "eval_return": ""} for e, s in enumerate(steps, 1)]
    fig = dqn.plot_rewards(rows, 475, [], None)
    FigureCanvasAgg(fig).draw()
    ax, top = fig.axes[0], fig.axes[0].child_axes[0]
    labels = [int(label.get_text().replace(",", "")) for label in top.get_xticklabels()]
    assert len(labels) >= 3
    for tick, label in zip(top.get_xticks(), labels, strict=True):
        drawn = ax.transData.inverted().transform(top.transData.transform((tick, 0)))[0]  # as an episode
        assert abs(drawn - np.interp(label, steps, range(1, 101))) < 0.01
