"""The notebook runs top to bottom in a real Jupyter kernel, and holds no copy of the script."""

import ast
import os
import re
import shutil

import nbformat
from conftest import ROOT, SCRIPT
from nbclient import NotebookClient

NOTEBOOK = ROOT / "notebook.ipynb"
MAX_SOURCE_LINES = 45  # the longest piece of the script the notebook may show at once


def defined_names(source: str) -> set[str]:
    return {
        node.name
        for node in ast.walk(ast.parse(source))
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef)
    }


def code_cells(notebook) -> list[str]:
    return [cell.source for cell in notebook.cells if cell.cell_type == "code"]


def outputs_of(notebook) -> list:
    return [o for cell in notebook.cells if cell.cell_type == "code" for o in cell.outputs]


def displayed_sources(outputs) -> list[str]:
    """The text of every IPython.display.Code the notebook showed (pygments HTML beside plain text)."""
    return [
        "".join(o.data["text/plain"])
        for o in outputs
        if o.output_type == "display_data" and 'class="highlight"' in "".join(o.data.get("text/html", ""))
    ]


def test_the_notebook_defines_nothing_the_script_defines():
    notebook = nbformat.read(NOTEBOOK, as_version=4)
    in_notebook = set().union(*(defined_names(source) for source in code_cells(notebook)))
    assert not in_notebook & defined_names(SCRIPT.read_text())
    # and it does use the script: it imports it and shows its source
    joined = "\n".join(code_cells(notebook))
    assert "import dqn_cartpole as dqn" in joined and "inspect.getsource(dqn." in joined


def test_the_notebook_runs_top_to_bottom(monkeypatch, tmp_path):
    monkeypatch.setenv("DQN_NOTEBOOK_QUICK", "1")  # shorter training runs than the committed ones
    monkeypatch.delenv("DISPLAY", raising=False)
    # In a folder of its own, as a learner's first run: the runs it trains land there, not in the repository.
    monkeypatch.setenv("PYTHONPATH", str(ROOT))
    (tmp_path / "models").mkdir()
    shutil.copyfile(ROOT / "models" / "cartpole_dqn.keras", tmp_path / "models" / "cartpole_dqn.keras")
    notebook = nbformat.read(NOTEBOOK, as_version=4)
    client = NotebookClient(
        notebook, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}
    )
    client.execute()  # raises CellExecutionError on the first cell that fails
    outputs = outputs_of(notebook)
    assert not [o for o in outputs if o.output_type == "error"]
    assert not ["".join(o.text) for o in outputs if o.output_type == "stream" and o.name == "stderr"]
    images = [o for o in outputs if "image/png" in o.get("data", {}) or "image/gif" in o.get("data", {})]
    # epsilon schedules, sitting 1's solving run, experiments 1-4 (3 is plot_rewards' figure, 4 has Double DQN
    # beside plain), two animations
    assert len(images) == 8
    assert os.path.isfile(tmp_path / "plots" / "notebook" / "sitting1_1" / "rewards.png")
    assert os.path.isfile(tmp_path / "plots" / "notebook" / "default_1" / "rewards.png")
    # the loop is shown in pieces: every piece of source on screen is short, and there are many
    sources = displayed_sources(outputs)
    assert len(sources) >= 8  # what Part 1 holds beyond these is named at the break (the last test)
    assert "def train(" in "".join(sources) and "class ReplayMemory" in "".join(sources)
    # the update in the order it is explained: loss, gradient step, target update
    pieces = ("def td_loss(", "def gradient_step(", "def update_target(")
    order = [next(i for i, source in enumerate(sources) if piece in source) for piece in pieces]
    assert order == sorted(order)
    assert max(len(source.splitlines()) for source in sources) <= MAX_SOURCE_LINES


def test_the_notebook_maps_the_article_and_answers_its_exercises():
    """The article's loop beside ours, and "try it" exercises (one the linear Q-function): the notebook runs each
    below the list, then answers each under a <details> block, so a learner predicts before reading its numbers."""
    notebook = nbformat.read(NOTEBOOK, as_version=4)
    prose = "\n".join(cell.source for cell in notebook.cells if cell.cell_type == "markdown")
    for article_line in ("model.predict", "targets[range(batch), action]", "model.fit", "done"):
        assert article_line in prose
    assert "batch_dims=1" in prose and "double_dqn=True" in prose and "--human" in prose
    cells = notebook.cells
    listed = next(i for i, cell in enumerate(cells) if cell.cell_type == "markdown" and "`try_it(" in cell.source)
    exercises = [line for line in cells[listed].source.splitlines() if line[:1].isdigit() and "`try_it(" in line]
    assert 3 <= len(exercises) <= 5 and any("hidden_units=()" in line for line in exercises)
    runs = next(i for i, c in enumerate(cells) if c.cell_type == "code" and "dict(hidden_units=())" in c.source)
    answers = next(cell.source for cell in cells[runs + 1 :] if cell.cell_type == "markdown")
    assert listed < runs and answers.count("<details>") == answers.count("</details>") == len(exercises)


def test_the_committed_outputs_show_the_script_as_it_is_now():
    """A stale committed copy would teach code the script no longer has: re-execute it after a change."""
    notebook = nbformat.read(NOTEBOOK, as_version=4)
    outputs = outputs_of(notebook)
    script_lines = {line.strip() for line in SCRIPT.read_text().splitlines()}
    sources = displayed_sources(outputs)  # some join two pieces, some are dedented methods: compare line by line
    assert len(sources) >= 8
    stale = [line for source in sources for line in source.splitlines() if line.strip() not in script_lines]
    assert not stale, f"re-execute the notebook: these lines changed since its outputs were saved: {stale[:3]}"


def test_settings_appear_only_once_section_9_introduces_the_evaluation():
    """Sections 1-8 teach the algorithm with Config; Settings (evaluation, stopping) comes with §9's whole run."""
    cells = nbformat.read(NOTEBOOK, as_version=4).cells
    first = next(i for i, cell in enumerate(cells) if "Settings" in cell.source or "preset" in cell.source)
    introduced = next(i for i, cell in enumerate(cells) if cell.cell_type == "markdown" and "*screen*" in cell.source)
    assert "## 9." in "".join(cell.source for cell in cells[:introduced]) and first == introduced
    assert "preset" not in "".join(cell.source for cell in cells[: introduced + 2])  # the article's preset: §14


def test_sitting_1_ends_before_the_engineering_begins():
    """The core path (§1-§9) ends at a marked point; autoreset in full, compiling and seeding come after it."""
    cells = nbformat.read(NOTEBOOK, as_version=4).cells
    end = next(i for i, cell in enumerate(cells) if "**End of sitting 1.**" in cell.source)
    core = "".join(cell.source for cell in cells[:end])
    assert "## 9." in core and "## 10." not in core
    # §7 uses learn as one call of K gradient steps; its loop (tf.range) and why it is compiled wait for §11
    assert "SeedSequence" not in core and "optimizer.build" not in core and "XLA" not in core


def part_1_pieces() -> list[tuple[str, bool, ast.AST]]:
    """Part 1's classes and functions, and the methods of its classes: (name, is a class with methods, node)."""
    script = SCRIPT.read_text()
    lines = script.splitlines()
    first, last = (next(i for i, line in enumerate(lines) if line.startswith(m)) for m in ("# Part 1", "# Part 2"))
    pieces = []
    for node in ast.parse(script).body:
        if isinstance(node, ast.ClassDef | ast.FunctionDef) and first < node.lineno <= last:
            methods = [m for m in node.body if isinstance(m, ast.FunctionDef)] if isinstance(node, ast.ClassDef) else []
            pieces.append((node.name, bool(methods), node))
            pieces += [(f"{node.name}.{m.name}", False, m) for m in methods]
    return pieces


def part_1_pieces_not_shown(shown: str) -> set[str]:
    """Part 1's pieces (of a class shown in part: its methods) whose first line was never shown."""
    lines = SCRIPT.read_text().splitlines()
    shown_lines = {line.strip() for line in shown.splitlines()}
    missing, shown_names = set(), set()
    for name, has_methods, node in part_1_pieces():
        if lines[node.lineno - 1].strip() in shown_lines:
            shown_names.add(name)
        elif not has_methods and name.split(".")[0] not in shown_names:
            missing.add(name)
    return missing


def test_part_1_holds_nothing_the_notebook_did_not_show():
    """The break sends the learner to Part 1 saying nothing there is new: every piece's source was shown, and
    Config (too long to show) field by field in §14's table, whose outputs must name each of its fields."""
    notebook = nbformat.read(NOTEBOOK, as_version=4)
    assert part_1_pieces_not_shown("\n".join(displayed_sources(outputs_of(notebook)))) == {"Config"}
    table = next(cell for cell in notebook.cells if cell.cell_type == "code" and "explained_in" in cell.source)
    shown = "".join(o.get("text", "") + o.get("data", {}).get("text/markdown", "") for o in table.outputs)
    config = next(node for name, _, node in part_1_pieces() if name == "Config")
    fields = [statement.target.id for statement in config.body if isinstance(statement, ast.AnnAssign)]
    named = set(re.findall(r"\w+", shown))  # whole words: `episodes` is not found inside `eval_episodes`
    assert len(fields) > 15 and not [name for name in fields if name not in named]
    pointer = next(cell.source for cell in notebook.cells if "Nothing there is new to you" in cell.source)
    assert "`Config`" in pointer and "§14" in pointer
