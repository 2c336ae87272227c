"""tests/forks.py: its statistics against hand-worked examples, and its forks exact on a tiny budget."""

import json
import math

import forks
import numpy as np
import pytest
from conftest import ROOT, SCRIPT

# A budget on which seed 0 passes a check at 15 (not 475) within seconds, and forks of 2,000 env steps.
TINY = {"learning_starts": 256, "batch_size": 32, "memory_size": 2000}
THRESHOLD, STAY = 15, 2000


def test_wilcoxon_exact_by_hand():
    # d = 1, -2, 3, 4, 5: ranks 1..5, W+ = 13, W- = 2. Of the 32 sign patterns, W- <= 2 in 3 ({}, {1}, {2}),
    # and W+ <= 2 in 3: p = 6/32. A zero difference is dropped.
    for x in ([1, -2, 3, 4, 5], [0, 1, -2, 3, 4, 5]):
        test = forks.wilcoxon(x, np.zeros(len(x)))
        assert (test["n"], test["w_plus"], test["w_minus"]) == (5, 13, 2)
        assert test["p"] == pytest.approx(6 / 32) and test["method"] == "exact"
    assert forks.wilcoxon([2, 3, 4, 5, 6, 7], [1] * 6)["p"] == pytest.approx(2 / 64)  # all six up: 2 patterns of 64
    # Ties: |d| = 1, 1, 1, 2 rank 2, 2, 2, 4; W- = 2. Sums of negative ranks <= 2: {} and each single 2, 4 of 16.
    test = forks.wilcoxon([1, 1, -1, 2], [0, 0, 0, 0])
    assert (test["w_plus"], test["w_minus"]) == (8, 2) and test["p"] == pytest.approx(0.5)
    assert forks.wilcoxon([0.5, 0.5], [0.5, 0.5])["p"] == 1.0  # nothing differs


def test_wilcoxon_normal_close_to_exact():
    d = np.random.default_rng(0).normal(0.3, 1, size=25)
    exact, normal = forks.wilcoxon(d, 0 * d), forks.wilcoxon(d, 0 * d, exact_up_to=0)
    assert normal["method"] == "normal" and exact["method"] == "exact"
    assert normal["p"] == pytest.approx(exact["p"], abs=0.01)
    assert forks.wilcoxon(d, 0 * d)["p"] == forks.wilcoxon(0 * d, d)["p"]  # two-sided


def test_ranks_and_spearman():
    assert forks.average_ranks([10, 20, 20, 5]).tolist() == [2, 3.5, 3.5, 1]
    assert forks.spearman([1, 2, 3, 4], [9, 7, 5, 1]) == pytest.approx(-1)
    assert math.isnan(forks.spearman([1, 2, 3], [4, 4, 4]))  # a constant side has no ranks to correlate


def test_parse():
    assert forks.parse_post("today") == ("today", forks.Post())
    name, post = forks.parse_post("x=learning_rate=1e-4,hard_every=800,one_step=1")
    assert (name, post.learning_rate, post.target_tau, post.hard_every, post.one_step) == ("x", 1e-4, 0.005, 800, True)
    assert forks.parse_seeds(["0-3", "7"]) == [0, 1, 2, 3, 7]


@pytest.fixture(scope="module")
def dqn():
    return forks.load_script(SCRIPT)


def test_forks_exact_and_restored(dqn):
    """Fork 0 is the run that goes on without a snapshot, step for step, even after other forks ran from the state."""
    posts = {"first": forks.Post(), "hard": forks.Post(hard_every=16, memory_size=4000), "again": forks.Post()}
    check, records = forks.run_seed(dqn, TINY, posts, 0, 2, STAY, 6000, say=lambda line: None, threshold=THRESHOLD)
    assert check["solved"] and check["step"] < 6000 and check["diagnostics"]["check_margin"] >= 0
    by = {(r["post_name"], r["k"]): r for r in records}
    assert set(by) == {(name, k) for name in posts for k in (0, 1)}

    class Straight(forks.Screens):  # the script's --no-early-stop run: today's rates from its check on, no snapshot
        def evaluate(self, run):
            was = self.solved
            super().evaluate(run)
            if self.solved and not was:
                self.stop, self.at = False, run.env_steps
                forks.apply_post(dqn, run, forks.Post())
                run.config.total_steps = run.env_steps + STAY

    run = dqn.new_run(dqn.Config(**TINY, seed=0, total_steps=6000, episodes=10**9))
    straight = Straight(dqn, 0, "CartPole-v1", THRESHOLD)
    dqn.train(run, straight)
    straight.finish(run)
    assert straight.at == check["step"]
    later = [value for at, value in straight.screens if at > straight.at]
    assert len(later) >= 2
    assert by["first", 0]["screens"] == later and by["again", 0]["screens"] == later  # restored in full
    assert by["first", 1]["screens"] == by["again", 1]["screens"]  # fork k's own streams, the same each time
    assert all(0 <= r["share"] <= 1 for r in records)


def test_command_line_and_report(tmp_path, capsys):
    out = tmp_path / "r.jsonl"
    with open(out, "w") as f:  # two settings' records as `run` writes them: 3 seeds, K = 2
        for setting, shares in (("defaults", [1.0, 0.5, 0.2]), ("fast", [1.0, 0.25, None])):
            for seed, share in enumerate(shares):
                solved = share is not None
                diagnostics = {"mean_gap": seed} if solved else None
                check = {"type": "check", "setting": setting, "seed": seed, "solved": solved, "step": 1000 * (seed + 1),
                         "seconds": 60.0, "diagnostics": diagnostics}  # fmt: skip
                f.write(json.dumps(check) + "\n")
                for k in range(2 if solved else 0):
                    fork = {"type": "fork", "setting": setting, "seed": seed, "post_name": "today", "k": k,
                            "share": share, "seconds": 30.0}  # fmt: skip
                    f.write(json.dumps(fork) + "\n")
    forks.main(["report", str(out)])
    text = capsys.readouterr().out
    assert "| defaults/today | 0-2 | 2 | 2,000 | 56.7% | 1/3 | - | 6.0 | (baseline) |" in text
    # fast: seed 2 unsolved (share 0); differences 0, -0.25, -0.2: two nonzero, both down: p = 2 * 1/4
    assert "| fast/today | 0-2 | 2 | 1,500 (2 solved) | 41.7% | 1/3 | 0.500 (2) | 5.0 | fails:" in text
    assert str(ROOT) not in text
