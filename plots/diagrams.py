"""Draws the notebook's two pictures: CartPole's state, limits and actions, and one DQN training step's data flow.
Run from the repository root: .venv/bin/python plots/diagrams.py [--out DIR] (writes cartpole.png, data_flow.png)."""

import argparse
import math
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from matplotlib.patches import Arc, FancyArrowPatch, FancyBboxPatch, Rectangle

ROOT = Path(__file__).resolve().parents[1]
DPI = 110
RED, BLUE, GREEN, GREY = "tab:red", "tab:blue", "tab:green", "0.35"


def save(fig, path: Path) -> None:
    fig.savefig(path, dpi=DPI, metadata={"Software": None})
    plt.close(fig)


def arrow(ax, start, end, color="black", style="-|>", **kwargs):
    ax.add_patch(FancyArrowPatch(start, end, arrowstyle=style, mutation_scale=14, color=color, lw=1.5, **kwargs))


def draw_cartpole(path: Path) -> None:
    import gymnasium as gym

    env = gym.make("CartPole-v1")
    x_limit, theta_limit = env.unwrapped.x_threshold, math.degrees(env.unwrapped.theta_threshold_radians)
    pole, max_steps = 2 * env.unwrapped.length, env.spec.max_episode_steps
    env.close()
    x, lean, width, height = 1.0, 8.0, 0.5, 0.3  # the cart's centre, the pole's angle (degrees), the cart's size

    fig, ax = plt.subplots(figsize=(10, 4.6))
    fig.subplots_adjust(0.01, 0.01, 0.99, 0.92)
    ax.set(xlim=(-3.1, 3.1), ylim=(-0.95, 1.6), aspect="equal")
    ax.axis("off")
    ax.set_title("CartPole-v1: observation = (x, x′, θ, θ′)", fontsize=13)
    ax.plot([-x_limit - 0.5, x_limit + 0.5], [0, 0], color=GREY, lw=3)  # the track
    for side in (-1, 1):  # the track's limits
        ax.plot([side * x_limit] * 2, [-0.15, 1.1], color=RED, lw=2)
        limit = f"{side * x_limit:+g}".replace("-", "−")
        ax.text(side * x_limit, 1.15, f"x = {limit}: terminated", color=RED, ha="center", va="bottom", fontsize=11)
    ax.plot([0, 0], [-0.12, 0.12], color="black", lw=1.5)  # the track's centre
    ax.text(0, -0.2, "0", ha="center", va="top", fontsize=11)

    # the cart, its velocity and the two actions
    ax.add_patch(Rectangle((x - width / 2, 0), width, height, facecolor="0.8", edgecolor="black", lw=1.5))
    arrow(ax, (x - 0.12, height / 2), (x + 0.17, height / 2), color=BLUE)
    ax.text(x + 0.2, height + 0.02, "x′", color=BLUE, ha="left", va="bottom", fontsize=12)
    arrow(ax, (x - width / 2 - 0.05, height / 2), (x - width / 2 - 0.5, height / 2), color=GREEN)
    ax.text(x - width / 2 - 0.55, height / 2, "push left\n(action 0)", color=GREEN, ha="right", va="center")
    arrow(ax, (x + width / 2 + 0.05, height / 2), (x + width / 2 + 0.5, height / 2), color=GREEN)
    ax.text(x + width / 2 + 0.55, height / 2, "push right\n(action 1)", color=GREEN, ha="left", va="center")

    # x: from the track's centre to the cart's centre
    ax.plot([x, x], [-0.05, -0.45], color="black", lw=0.8, ls=":")
    arrow(ax, (0, -0.4), (x, -0.4), style="<|-|>")
    ax.text(x / 2, -0.45, "x (cart position)", ha="center", va="top", fontsize=12)

    # the pole, its angle, its limits and its angular velocity
    pivot = (x, height)
    tip = (x + pole * math.sin(math.radians(lean)), height + pole * math.cos(math.radians(lean)))
    ax.plot([pivot[0], tip[0]], [pivot[1], tip[1]], color="saddlebrown", lw=7, solid_capstyle="round")
    ax.plot([x, x], [height, height + 1.15], color="black", lw=0.8, ls=":")  # vertical
    for side in (-1, 1):
        angle = math.radians(side * theta_limit)
        ax.plot([x, x + 1.2 * math.sin(angle)], [height, height + 1.2 * math.cos(angle)], color=RED, ls="--", lw=1.3)
    ax.text(x - 0.3, height + 1.17, f"±{theta_limit:g}°: terminated", color=RED, ha="right", va="center", fontsize=11)
    ax.add_patch(Arc(pivot, 1.3, 1.3, theta1=90 - lean, theta2=90, color=BLUE, lw=2))
    mid = (x + 0.65 * math.sin(math.radians(lean / 2)), height + 0.65 * math.cos(math.radians(lean / 2)))
    ax.annotate(
        "θ",
        mid,
        (x + 0.45, height + 0.75),
        color=BLUE,
        fontsize=12,
        va="center",
        arrowprops={"arrowstyle": "-", "color": BLUE, "lw": 0.8},
    )
    arrow(
        ax, (tip[0] - 0.12, tip[1] + 0.07), (tip[0] + 0.14, tip[1] - 0.08), color=BLUE, connectionstyle="arc3,rad=-0.5"
    )
    ax.text(tip[0] + 0.2, tip[1], "θ′", color=BLUE, ha="left", va="center", fontsize=12)

    ax.text(0, -0.85, f"+1 reward per step while neither limit is passed; {max_steps:,} steps: truncated", ha="center")
    save(fig, path)


def number(value) -> str:
    return f"{value:,}" if isinstance(value, int) else str(round(value, 10))


def data_flow_labels(config) -> dict[str, str]:
    """Every text of the data-flow picture, each number read from `config` (a dqn_cartpole.Config)."""
    if config.epsilon_schedule == "linear":
        decay = f"over {number(config.epsilon_decay_steps)} env steps"
    else:
        decay = f"× {number(config.epsilon_decay)} per episode"
    if config.double_dqn:
        picked = "a′ picked by the online network (Double DQN)"
    else:
        picked = "a′ the target network's best action"
    return {
        "env": f"{number(config.num_envs)} CartPoles\n(vector env)",
        "transitions": f"{number(config.num_envs)} transitions\n(s, a, r, s′, terminated)\nper vector step",
        "memory": f"replay memory (deque):\nthe last {number(config.memory_size)} transitions",
        "batches": f"every {number(config.train_every)} env steps:\n"
        f"{number(config.steps_per_execution)} mini-batches of {number(config.batch_size)}",
        "online": "online network\nQ(s, a)",
        "target": "target network\nQ_target(s′, ·)",
        "td_target": f"TD target\nr + γ·Q_target(s′, a′)·(1 − terminated),\n{picked};\nγ = {number(config.gamma)}",
        "loss": f"{'Huber loss' if config.loss == 'huber' else 'squared error'}\non Q(s, a) of the taken action",
        "adam": f"Adam (lr {number(config.learning_rate)},\ngradient norm clipped at {number(config.max_grad_norm)})",
        "update": "new weights",
        "q_taken": "Q(s, a)",
        "polyak": f"Polyak, after each gradient step:\ntarget ← {number(config.target_tau)}·online"
        f" + {number(1 - config.target_tau)}·target",
        "epsilon": f"ε-greedy actions\n(ε {number(config.epsilon_start)} → {number(config.epsilon_end)}\n{decay})",
        "actions": f"{number(config.num_envs)} actions",
    }


def draw_data_flow(path: Path, labels: dict[str, str]) -> None:
    fig, ax = plt.subplots(figsize=(10, 7.6))
    fig.subplots_adjust(0, 0, 1, 1)
    ax.set(xlim=(0, 10), ylim=(0, 7.6), aspect="equal")
    ax.text(5, 7.3, "One training step of the DQN, with dqn_cartpole.Config()'s defaults", ha="center", fontsize=13)
    ax.axis("off")
    boxes = {  # centre x, centre y, width, height (inches)
        "env": (1.6, 6.5, 2.4, 0.75),
        "memory": (7.2, 6.5, 4.2, 0.75),
        "epsilon": (1.6, 4.4, 2.8, 1.0),
        "online": (5.0, 4.4, 2.0, 0.75),
        "target": (8.6, 4.4, 2.2, 0.75),
        "td_target": (7.25, 2.4, 4.1, 1.2),
        "loss": (7.4, 0.7, 3.6, 0.75),
        "adam": (2.6, 0.7, 3.6, 0.75),
    }
    for key, (cx, cy, w, h) in boxes.items():
        color = "#dbe9f6" if key in ("online", "target") else "#eeeeee"
        ax.add_patch(FancyBboxPatch((cx - w / 2, cy - h / 2), w, h, boxstyle="round,pad=0.05", fc=color, ec="black"))
        ax.text(cx, cy, labels[key], ha="center", va="center", fontsize=11)

    def edge(key, side):
        cx, cy, w, h = boxes[key]
        return {
            "l": (cx - w / 2 - 0.07, cy),
            "r": (cx + w / 2 + 0.07, cy),
            "t": (cx, cy + h / 2 + 0.07),
            "b": (cx, cy - h / 2 - 0.07),
        }[side]

    def label(key, xy, color=GREY, **kwargs):
        ax.text(*xy, labels[key], ha="center", va="center", fontsize=10, color=color, **kwargs)

    arrow(ax, edge("env", "r"), edge("memory", "l"))
    label("transitions", (3.95, 5.95))
    arrow(ax, (5.4, 6.05), (5.4, 4.85))  # mini-batches to both networks
    arrow(ax, (8.6, 6.05), (8.6, 4.85))
    label("batches", (7.0, 5.45))
    arrow(ax, edge("online", "r"), edge("target", "l"), color=BLUE)
    label("polyak", (6.75, 3.7), color=BLUE)
    arrow(ax, (5.3, 4.0), (5.6, 3.07))  # both networks into the TD target
    arrow(ax, (8.6, 4.0), (8.3, 3.07))
    arrow(ax, (4.6, 4.0), (5.9, 1.12), connectionstyle="arc3,rad=0.25")  # Q(s, a) into the loss
    label("q_taken", (4.55, 2.2))
    arrow(ax, (7.4, 1.73), (7.4, 1.12))
    arrow(ax, edge("loss", "l"), edge("adam", "r"))
    arrow(ax, (1.6, 1.12), (4.1, 4.0), connectionstyle="arc3,rad=-0.05")
    label("update", (2.75, 2.3), rotation=50)
    arrow(ax, edge("online", "l"), edge("epsilon", "r"))
    arrow(ax, edge("epsilon", "t"), edge("env", "b"))
    label("actions", (2.15, 5.5))
    save(fig, path)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=ROOT / "plots", help="folder to write the PNGs to")
    out = parser.parse_args(argv).out
    out.mkdir(parents=True, exist_ok=True)
    sys.path.insert(0, str(ROOT))
    import dqn_cartpole as dqn

    draw_cartpole(out / "cartpole.png")
    draw_data_flow(out / "data_flow.png", data_flow_labels(dqn.Config()))


if __name__ == "__main__":
    main()
