"""The decision after each evaluation, `judge`, as a table; and the same decisions in a real run (scripted env)."""

import dataclasses
import math

import numpy as np
import pytest

import dqn_cartpole as dqn
from dqn_cartpole import Standing, Verdict

T, STEP, EP = 475.0, 4000, 7  # CartPole's threshold; the env step and episode of the evaluation judged
FRESH = Standing()
SOLVED = Standing(best_screen=480.0, best_check=476.0, best_episode=5, screened_at=2000, solved_at=3000)
FAILED = Standing(best_screen=490.0, best_episode=4, screened_at=2000)  # a screen at 490 whose check failed


def best(was, screen, check=-math.inf, **changes):
    return dataclasses.replace(was, best_screen=screen, best_check=check, best_episode=EP, **changes)


# (what was decided before, screen, check (None: not played), threshold, early_stop, the verdict)
TABLE = {
    "below the threshold, a first screen: best": (FRESH, 100.0, None, T, True, Verdict(best(FRESH, 100.0), best=True)),
    "below the threshold, a higher screen: best": (
        Standing(200.0, best_episode=3), 300.0, None, T, True, Verdict(best(Standing(200.0), 300.0), best=True)),
    "below the threshold, a lower screen: nothing": (
        Standing(200.0, best_episode=3), 150.0, None, T, True, Verdict(Standing(200.0, best_episode=3))),
    "below the threshold, an equal screen: nothing": (
        Standing(200.0, best_episode=3), 200.0, None, T, True, Verdict(Standing(200.0, best_episode=3))),
    "at the threshold the first time: the check is asked": (
        Standing(200.0, best_episode=3), 480.0, None, T, True,
        Verdict(Standing(200.0, best_episode=3, screened_at=STEP), check=True)),
    "exactly at the threshold: the check is asked": (
        FRESH, 475.0, None, T, True, Verdict(dataclasses.replace(FRESH, screened_at=STEP), check=True)),
    "the check passes: solved, best, stop": (
        Standing(200.0, best_episode=3), 480.0, 476.0, T, True,
        Verdict(best(FRESH, 480.0, 476.0, screened_at=STEP, solved_at=STEP), best=True, solved=True, stop=True)),
    "the check passes exactly at the threshold": (
        FRESH, 490.0, 475.0, T, True,
        Verdict(best(FRESH, 490.0, 475.0, screened_at=STEP, solved_at=STEP), best=True, solved=True, stop=True)),
    "the check passes without early stop: solved, best, no stop": (
        Standing(200.0, best_episode=3), 480.0, 476.0, T, False,
        Verdict(best(FRESH, 480.0, 476.0, screened_at=STEP, solved_at=STEP), best=True, solved=True)),
    "the check fails, a higher screen: best by the screen, not solved": (
        Standing(200.0, best_episode=3), 480.0, 400.0, T, True,
        Verdict(best(FRESH, 480.0, screened_at=STEP), best=True)),
    "the check fails again, a lower screen: nothing, the first screen's step kept": (
        FAILED, 480.0, 400.0, T, True, Verdict(FAILED)),
    "at the threshold again after a failed check: the check is asked again": (
        FAILED, 485.0, None, T, True, Verdict(FAILED, check=True)),
    "after solved, a higher screen: the check is asked": (SOLVED, 500.0, None, T, True, Verdict(SOLVED, check=True)),
    "after solved, a higher screen with a better check: best": (
        SOLVED, 500.0, 490.0, T, True, Verdict(
            dataclasses.replace(SOLVED, best_screen=500.0, best_check=490.0, best_episode=EP), best=True)),
    "after solved, a higher screen with an equal check: best": (
        SOLVED, 500.0, 476.0, T, False, Verdict(
            dataclasses.replace(SOLVED, best_screen=500.0, best_episode=EP), best=True)),
    "after solved, a higher screen with a worse check: nothing": (SOLVED, 500.0, 470.0, T, False, Verdict(SOLVED)),
    "after solved, an equal screen: nothing, no check": (SOLVED, 480.0, None, T, False, Verdict(SOLVED)),
    "after solved, a lower screen at the threshold: nothing, no check": (SOLVED, 478.0, None, T, False,
                                                                         Verdict(SOLVED)),
    "after solved, a screen below the threshold: nothing": (SOLVED, 100.0, None, T, False, Verdict(SOLVED)),
    "no threshold (an env without one): best by a higher screen, no check": (
        Standing(200.0, best_episode=3), 10_000.0, None, None, True, Verdict(best(FRESH, 10_000.0), best=True)),
    "no threshold, a lower screen: nothing": (
        Standing(200.0, best_episode=3), 100.0, None, None, True, Verdict(Standing(200.0, best_episode=3))),
    "no threshold, a first screen however low: best": (FRESH, -500.0, None, None, True,
                                                        Verdict(best(FRESH, -500.0), best=True)),
}  # fmt: skip


@pytest.mark.parametrize("was, screen, check, threshold, early_stop, expected", TABLE.values(), ids=TABLE.keys())
def test_judge(was, screen, check, threshold, early_stop, expected):
    if check is not None:  # a check is played only when judge asks for one, given the screen alone
        asked = dqn.judge(was, screen, None, threshold, STEP, EP, early_stop)
        assert asked.check and not (asked.best or asked.solved or asked.stop), asked
    verdict = dqn.judge(was, screen, check, threshold, STEP, EP, early_stop)
    assert verdict == expected
    if check is None and not expected.check and threshold is not None and screen >= threshold:
        assert was.solved_at is not None  # at the threshold, only a solved run decides without a check


@pytest.mark.parametrize("screen", [-1e9, 0.0, 475.0, 1e9])
def test_without_a_threshold_judge_never_asks_for_a_check(screen):
    for was in (FRESH, Standing(500.0, best_episode=1)):
        assert not dqn.judge(was, screen, None, None, STEP, EP, True).check


# ---- The same decisions in a run: Scripted-v0 (conftest) scripts each screen's and each check's mean return ----
from conftest import ScriptedEnv, main_lines  # noqa: E402

SCRIPTED = dqn.Settings(env_id="Scripted-v0", total_steps=4000, learning_starts=256, eval_every=400,
                        eval_episodes=3, confirm_episodes=5, checkpoint_every=40)  # fmt: skip


def evaluations(log):
    return [(row["env_steps"], row["eval_return"], row["check_return"]) for row in log.rows if row["eval_return"] != ""]


def test_an_early_stop_waits_until_the_check_also_reaches_the_threshold(tmp_path, capsys):
    # A screen at 500 whose check fails (training goes on), a low screen, then a screen and a check that pass.
    ScriptedEnv.script(screen=[500.0, 100.0, 490.0], check=[400.0, 480.0])
    log = dqn.train_and_save(SCRIPTED, tmp_path / "m", tmp_path / "p", progress=False)
    assert evaluations(log) == [(400, 500.0, 400.0), (800, 100.0, ""), (1200, 490.0, 480.0)]
    assert log.rows[-1]["env_steps"] == 1200  # it stopped right after the check that passed
    assert log.solved_step == 1200 and log.standing.screened_at == 400  # solved is the passed check, not the screen
    assert (log.standing.best_screen, log.standing.best_check) == (490.0, 480.0)
    assert log.best_episode == log.rows[-1]["episode"]  # the network that passed is best.keras
    best = dqn.read_state(log.paths.best)[1]
    assert best["env_steps"] == 1200 and best["log"]["standing"]["solved_at"] == 1200
    out = capsys.readouterr().out
    assert "check over 5 greedy episodes: mean return 400.0, training on" in out
    assert "solved: check over 5 greedy episodes: mean return 480.0 >= 475" in out and "stopping" in out
    assert out.index("screen:") < out.index("mean return 400.0") < out.index("solved:")


def scalar_rates(checkpoint) -> list[float]:
    """The optimizer's scalar float variables saved beside a checkpoint: its learning rate."""
    arrays, _ = dqn.read_state(checkpoint)
    return [float(a) for k, a in arrays.items() if k.startswith("optimizer_") and a.ndim == 0 and a.dtype.kind == "f"]


def test_training_on_after_the_check_slows_the_learner_once_and_a_resume_keeps_it(tmp_path, capsys):
    config = dqn.Settings(**vars(SCRIPTED) | {"early_stop": False, "total_steps": 2400, "checkpoint_every": 8})
    ScriptedEnv.script(screen=[500.0, 500.0], check=[400.0, 480.0], default_screen=300.0)
    log = dqn.train_and_save(config, tmp_path / "m", tmp_path / "p", progress=False)
    assert evaluations(log)[:3] == [(400, 500.0, 400.0), (800, 500.0, 480.0), (1200, 300.0, "")]
    assert log.solved_step == 800 and log.rows[-1]["env_steps"] == 2400  # solved, and it trained on to its budget
    out = capsys.readouterr().out
    assert out.count("training on with learning rate 0.0003, target tau 0.005") == 1, out
    slow, fast = np.float32(config.solved_learning_rate), np.float32(config.learning_rate)
    checkpoints = sorted(log.paths.models_dir.glob("episode_*.keras"))
    before = [c for c in checkpoints if dqn.read_state(c)[1]["env_steps"] < 800]
    after = [c for c in checkpoints if dqn.read_state(c)[1]["env_steps"] > 800]
    assert before and after
    assert all(scalar_rates(c) == [fast] for c in before) and all(scalar_rates(c) == [slow] for c in after)

    # Resumed, even with another --learning-rate, the run trains on with the solved rate, and says so.
    argv = ["train", "--resume", str(log.paths.models_dir), "--total-steps", "3200", "--learning-rate", "0.005"]
    code, out, err = main_lines(dqn.main, [*argv, "--quiet"])
    assert code == 0, err
    assert out[0] == f"resuming {log.paths.name} at {log.last_checkpoint.name}"
    assert any(line.startswith("note: this run passed its check at env step 800, so it trains on with learning "
                               "rate 0.0003 and target tau 0.005") for line in out), out  # fmt: skip
    assert any("could not be restored; they restart" in line for line in out)  # Scripted-v0 has no `state`
    latest = log.paths.models_dir / dqn.read_run_file(log.paths.models_dir)["latest"]
    assert dqn.read_state(latest)[1]["env_steps"] == 3200 and scalar_rates(latest) == [slow]

    # With the early stop back on, it is refused: a solved run stops at its check.
    code, out, err = main_lines(dqn.main, ["train", "--resume", str(latest), "--early-stop", "--total-steps", "4000"])
    assert code == 2 and len(err) == 1 and "pass --no-early-stop" in err[0], err


def test_an_env_without_a_threshold_keeps_the_best_screen_and_never_checks(tmp_path):
    ScriptedEnv.script(screen=[10.0, 30.0, 20.0, 1e6], check=[1e6] * 10)
    config = dqn.Settings(**vars(SCRIPTED) | {"env_id": "ScriptedNoThreshold-v0", "total_steps": 1600})
    log = dqn.train_and_save(config, tmp_path / "m", tmp_path / "p", progress=False)
    assert evaluations(log) == [(400, 10.0, ""), (800, 30.0, ""), (1200, 20.0, ""), (1600, 1e6, "")]
    assert log.solved_step is None and log.standing.best_screen == 1e6
    assert dqn.read_state(log.paths.best)[1]["env_steps"] == 1600
