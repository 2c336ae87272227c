import dataclasses
import math
import re
import subprocess
import sys

import pytest
from conftest import ROOT, TINY, main_lines

import dqn_cartpole as dqn


def test_the_article_preset_is_the_tutorials_table():
    a = dqn.PRESETS["article"]
    assert (a.episodes, a.epsilon_start, a.epsilon_decay, a.epsilon_end) == (1000, 0.4, 0.95, 0.1)
    assert a.epsilon_schedule == "episode"
    assert (a.gamma, a.memory_size, a.batch_size, a.learning_starts) == (0.95, 10_000, 16, 160)
    assert a.hidden_units == (16, 16, 16, 16) and a.loss == "mse" and a.learning_rate == 0.01
    assert (a.num_envs, a.train_every, a.steps_per_execution) == (1, 1, 1)  # a step after every env step
    assert a.target_tau == 1.0  # no separate target network: a copy after every step
    assert math.isinf(a.max_grad_norm)
    dqn.check_settings(a)


def test_each_article_value_a_config_docstring_names_is_the_presets():
    named = {}
    for name, doc in dqn.field_docs(dqn.Config).items():
        if match := re.search(r"\(the article's: ([0-9.,]+)\)", doc):
            named[name] = float(match.group(1).replace(",", ""))
    assert len(named) >= 4
    assert named == {name: getattr(dqn.ARTICLE, name) for name in named}


def test_the_article_epsilon_decays_per_episode_to_its_floor():
    a = dqn.PRESETS["article"]
    assert dqn.epsilon_at(a, env_steps=10**6, episodes=0) == 0.4
    assert dqn.epsilon_at(a, env_steps=0, episodes=2) == pytest.approx(0.4 * 0.95**2)
    assert dqn.epsilon_at(a, env_steps=0, episodes=100) == 0.1


def test_the_default_epsilon_falls_linearly_per_step():
    c = dqn.Config()
    assert dqn.epsilon_at(c, 0, 0) == c.epsilon_start
    half = dqn.epsilon_at(c, c.epsilon_decay_steps // 2, 0)
    assert half == pytest.approx((c.epsilon_start + c.epsilon_end) / 2)
    assert dqn.epsilon_at(c, 10 * c.epsilon_decay_steps, 0) == c.epsilon_end


def test_every_field_has_a_docstring_and_a_flag_of_the_same_name(capsys):
    docs = dqn.field_docs(dqn.Settings)
    names = [f.name for f in dataclasses.fields(dqn.Settings)]
    assert all(docs.get(name) for name in names)
    with pytest.raises(SystemExit):
        dqn.build_parser().parse_args(["train", "--help"])
    help_text = " ".join(capsys.readouterr().out.split())  # argparse wraps lines
    for f in dataclasses.fields(dqn.Settings):
        flag = "--" + f.name.replace("_", "-")
        assert flag in help_text, flag
        assert " ".join(docs[f.name].rstrip(".").split()[:4]) in help_text, f.name  # its docstring is its help
        value = {"bool": None, "int": "3", "float": "0.5", "str": "mse"}.get(f.type, "8")
        args = dqn.build_parser().parse_args(["train", flag] + ([value] if value else []))
        assert getattr(args, f.name) is not None, flag  # the flag sets the field of the same name


def test_flags_override_the_preset_and_only_the_flags_given():
    argv = ["train", "--preset", "article", "--gamma", "0.9", "--hidden-units", "8", "8", "--steps-per-execution", "2"]
    config = dqn.config_from_args(dqn.build_parser().parse_args(argv))
    assert config.gamma == 0.9 and config.hidden_units == (8, 8) and config.steps_per_execution == 2
    assert dataclasses.replace(config, gamma=0.95, hidden_units=(16,) * 4, steps_per_execution=1) == dqn.ARTICLE


def test_the_article_preset_trains_with_per_episode_epsilon(tmp_path):
    config = dataclasses.replace(dqn.PRESETS["article"], total_steps=600, eval_every=10**6)
    rows = dqn.train_and_save(config, tmp_path / "m", tmp_path / "p", progress=False).rows
    episodes = [row for row in rows if row["episode"] != ""]  # not the evaluation's row at the budget's end
    assert len(episodes) >= 5 and rows[-1]["loss"] != ""
    for row in episodes:  # epsilon while playing episode e is 0.4 * 0.95 ** (e - 1)
        assert row["epsilon"] == pytest.approx(max(0.1, 0.4 * 0.95 ** (row["episode"] - 1)), abs=1e-4)


def test_a_run_that_ends_on_its_budget_ends_with_an_evaluation_and_a_best_model(tmp_path):
    config = dqn.Settings(total_steps=1200, learning_starts=256, eval_every=10**6, eval_episodes=2)
    log = dqn.train_and_save(config, tmp_path / "m", tmp_path / "p", progress=False)
    assert log.rows[-1]["eval_return"] != "" and log.rows[-1]["env_steps"] == 1200 and log.paths.best.is_file()


def test_no_hidden_units_gives_the_articles_linear_q_function(tmp_path):
    config = dqn.config_from_args(dqn.build_parser().parse_args(["train", "--hidden-units"]))
    assert config.hidden_units == ()
    dqn.check_settings(config)  # allowed: Q(s, .) = W s + b
    run = dqn.new_run(dataclasses.replace(config, total_steps=1600, learning_starts=256))
    assert [layer.name for layer in run.agent.q_network.layers] == ["state", "q_values"]
    assert run.agent.q_network.count_params() == 4 * 2 + 2
    dqn.train(run)
    assert not math.isnan(run.loss)  # and it trains


def test_a_linear_q_run_from_the_command_line_trains_and_resumes_with_the_flag_again(tmp_path):
    folders = ["--models-dir", str(tmp_path / "m"), "--plots-dir", str(tmp_path / "p")]
    code, out, err = main_lines(dqn.main, ["train", "--hidden-units", *TINY, "--total-steps", "800", *folders])
    assert code == 0, err
    run = tmp_path / "m" / "CartPole-v1_1"
    assert dqn.load_q_network(run / "best.keras").count_params() == 4 * 2 + 2
    code, out, err = main_lines(dqn.main, ["train", "--resume", str(run), "--hidden-units", "--total-steps", "1200",
                                           "--quiet"])  # fmt: skip
    assert code == 0, err
    assert out[0].startswith("resuming CartPole-v1_1 at episode_"), out  # the flag again: the same run goes on


def test_the_module_imports_after_tensorflow_has_already_run_an_op():
    """A notebook may import TensorFlow and use it first; the thread settings then cannot change."""
    code = "import tensorflow as tf; tf.constant(1.0) + 1; import dqn_cartpole; print('imported')"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert result.returncode == 0 and result.stdout.strip() == "imported", result.stderr[-500:]
