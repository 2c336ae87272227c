"""Every number the prose states is one a reader can find: the prose is held to the outputs it describes.

The notebook: each number in a markdown cell must be a number of an output of a code cell above it (stream text,
text/plain, text/markdown, text/html without its tags and style sheet; images and their text stand-ins do not count;
the source the notebook shows through inspect.getsource is such an output), or of the source of a code cell above
it, or be allowed below (ALLOWED). A number written in code (an inline `span`, a fenced or indented block) quotes a
command or a line of code, so it may also be a number of dqn_cartpole.py's source.

The README's learner part: README.md from its start up to, not including, its "## Reference" heading (the opening,
"How to read it" and "Install and run"; the README's own sitting 1 reads "this page down to Reference"). Each of
its numbers must be a number of the committed notebook's outputs, anywhere, or of the settings the script defines
(the source of Config, Settings and ARTICLE), or allowed below; in code, of anywhere in dqn_cartpole.py.

"A number of" means: the text is cut into numbers by NUMBER, both sides, and a prose number is found when a number
of the same value is among them. Same value, not same text: "17,720" is 17720, "0.050" is 0.05, "1e-3" is 0.001,
"46%" and "688 µs" are 46 and 688 (the unit goes, the value stays); no rounding, so 11.6 is not 11.63. Comparing
sets of whole numbers, 17 is never found inside 17720. Small numbers are found easily (some output holds a 1 or a
2): the check catches a figure that changed or that no output shows, not every coincidence.
"""

import ast
import html
import re
from decimal import Decimal
from typing import NamedTuple

import nbformat
from conftest import ROOT, SCRIPT

NOTEBOOK = ROOT / "notebook.ipynb"
README = ROOT / "README.md"
LEARNER_PART_ENDS = "\n## Reference\n"

# A number: optionally signed, then one of: scientific (1e-3, 3e-4), with thousands separators (17,720, 1,000,000),
# a Python literal's underscores (10_000), or plain (475, 0.05). The lookarounds leave out:
# - a number inside an identifier or name: a letter, digit, "_" or "." right before it (CartPole-v1, float32,
#   x86_64, episode_0137, sitting1_1) or a letter or "_" right after it (2D); "x" after it is a factor (1.96x);
# - a version of three parts or more (box2d==2.3.10): a "." and a digit right after it, or right before it;
# - a sign after a digit or a letter: 1-2 is a range (1 and 2), not 1 and -2. A sign is "-", "−" or "+"; "±4.8" is
#   4.8. A unit or "%" after a number is not part of it (688 µs, 46%: 688, 46).
NUMBER = re.compile(
    r"(?<![A-Za-z0-9_.])(?P<sign>[-−+](?=\d))?"
    r"(?P<body>\d+(?:\.\d+)?[eE][-+]?\d+|\d{1,3}(?:,\d{3})+(?:\.\d+)?|\d+(?:_\d+)+|\d+(?:\.\d+)?)"
    r"(?![0-9A-Za-wyz_]|\.\d)"
)

# What of a markdown text is no number, blanked before NUMBER reads it (blanked, so positions stay):
NOT_NUMBERS = [
    re.compile(r"\]\([^)\s]*\)"),  # a link's or image's address: [text](tests/README.md)
    re.compile(r"https?://\S+"),  # a bare URL
    re.compile(r"\[\^[^\]\s]+\]:?"),  # a footnote marker, [^1]
    re.compile(r"<[^>\n]+>"),  # an HTML tag
    re.compile(r"^#{1,6}[ \t]+\d+(?:\.\d+)*\.?(?=\s)", re.M),  # a heading's section number: "## 9. The loop"
    re.compile(r"^[ \t]*\d+[.)](?=\s)", re.M),  # a list item's number: "1. **Sitting 1** ..."
    # A name of a part of the notebook or the script: §9, §1-§9, section 6, sections 5 and 6, sitting 1, Part 2,
    # experiments 2 and 4, exercise 1 (names, the notebook's own headings, not figures).
    re.compile(
        r"(?:§|\b(?:[Ss]ections?|[Ss]ittings?|[Pp]arts?|[Ee]xperiments?|[Ee]xercises?)[ \t]+)\d+"
        r"(?:[ \t]*(?:-|–|,|and|or)[ \t]*§?\d+\b)*"
    ),
]
# Code: a fenced block, an inline span, or an indented block (4 spaces or a tab, after a blank line).
CODE = re.compile(r"^```.*?^```|`[^`\n]+`|(?:\A|(?<=\n\n))(?:(?: {4}|\t)[^\n]*(?:\n|\Z))+", re.S | re.M)

# Numbers that need no output, each by a phrase of its sentence (matched with any whitespace between its words; the
# numbers inside the phrase are the ones it allows, there only) and why. The article's figures are quoted from the
# article (shared/article-brief.md): they describe its code, which the notebook does not run.
ALLOWED = {
    # the article's settings, before §14's table prints them
    "the article's 0.01": "the article's learning rate, quoted from the article",
    "the article's four of 16": "the article's network, four hidden layers of 16, quoted from the article",
    "the article's 160": "the article's memory length before training, quoted from the article",
    "(the article used 16)": "the article's batch size, quoted from the article",
    "starts at 0.4": "the article's first epsilon, quoted from the article",
    "best at episode 230 of 1000": "the article's result: its best of 1000 episodes, quoted from the article",
    # facts of CartPole-v1 as Gymnasium defines it, and of other envs and papers: no run changes them
    "gets +1 while the pole is up": "CartPole-v1's reward, by its definition",
    "past 12° or the cart left the track (±2.4)": "CartPole-v1's failure limits, by its definition",
    "the 500-step time limit": "CartPole-v1's time limit, by its definition (§1 plays before any output shows it)",
    "0.419 rad = 24°": "the printed 0.419 rad, in degrees",
    "the 0.21 rad limit": "the 12° failure limit, in radians",
    "-100 for Acrobot, 200 for LunarLander": "Gymnasium's reward_threshold of each env, by their definitions",
    "The 2015 DQN paper": "a year in a citation",
    "stays at -200": "MountainCar-v0's return when the car never reaches the flag: -1 for each of its 200 steps",
    # what a figure draws, which no text output can show
    "their 20-episode mean": "the plot's rolling window, named in its legend (plot_rewards: window 20)",
    "copied it every 10,000 gradient": "the Nature paper's C, a fact of the paper",
    # commands the prose gives the reader to run, which the notebook does not run
    "`try_it(memory_size=200, learning_starts=200)`": "exercise 4's command, listed above the cell that runs it",
    "`--total-steps 200000`": "the room the prose suggests giving LunarLander: a flag for the reader's command",
    # the README's learner part
    "(about 100 minutes)": "a reading time that cold readers estimated, no program's output",
    "(about 8 minutes)": "a reading time that cold readers estimated, no program's output",
    "about 45 minutes": "a reading time that cold readers estimated, no program's output",
    "about 35)": "a reading time that cold readers estimated, no program's output",
    "straight through (about 15)": "a reading time that cold readers estimated, no program's output",
    "Python 3.11, 3.12 or 3.13": "the Python versions the install is checked on: versions, not figures",
}


class Number(NamedTuple):
    value: Decimal
    start: int
    end: int
    in_code: bool


class Problem(NamedTuple):
    where: str  # "cell 10" or "README line 12"
    number: str  # as written
    words: str  # a few words of its sentence

    def __str__(self) -> str:
        return f"{self.where}: {self.number!r} in {self.words!r}"


def value_of(match: re.Match) -> Decimal:
    value = Decimal(re.sub("[,_]", "", match["body"]))
    return -value if match["sign"] in ("-", "−") else value


def values_in(text: str) -> set[Decimal]:
    """Every number of an output or a source, by value."""
    return {value_of(match) for match in NUMBER.finditer(text)}


def prose_numbers(markdown: str) -> list[Number]:
    """The numbers of a markdown text, but for what NOT_NUMBERS blanks, each marked whether it is in code."""
    blank = markdown
    for pattern in NOT_NUMBERS:
        blank = pattern.sub(lambda m: " " * len(m[0]), blank)
    code = [match.span() for match in CODE.finditer(markdown)]
    return [
        Number(value_of(m), m.start(), m.end(), any(a <= m.start() < b for a, b in code))
        for m in NUMBER.finditer(blank)
    ]


def phrase_pattern(phrase: str) -> re.Pattern:
    return re.compile(r"\s+".join(map(re.escape, phrase.split())))


def allowed(markdown: str, number: Number) -> bool:
    for phrase in ALLOWED:
        for found in phrase_pattern(phrase).finditer(markdown):
            if found.start() <= number.start and number.end <= found.end():
                return True
    return False


def words_around(text: str, start: int, before: int = 6, after: int = 4) -> str:
    """A few words of the paragraph around the number at text[start]: enough for a writer to find its sentence."""
    first, last = text.rfind("\n\n", 0, start) + 1, text.find("\n\n", start)
    last = len(text) if last < 0 else last
    words = list(re.finditer(r"\S+", text[first:last]))
    at = next(i for i, word in enumerate(words) if word.end() > start - first)
    return " ".join(word[0] for word in words[max(0, at - before) : at + after + 1])


def output_text(cell) -> str:
    """What a code cell's outputs show as text: streams, plain text, markdown, and HTML without tags or styles."""
    texts = []
    for output in cell.get("outputs", []):
        if output.output_type == "stream":
            texts.append(output.text)
        data = output.get("data", {})
        if any(kind.startswith("image/") for kind in data):
            continue  # an image, and its text/plain stand-in ("<Figure size 1000x300 with 2 Axes>"), shows no text
        texts += [data[kind] for kind in ("text/plain", "text/markdown") if kind in data]
        if "text/html" in data:
            page = re.sub(r"<style.*?</style>", " ", data["text/html"], flags=re.S)  # the CSS: 125%, 5px
            texts.append(html.unescape(re.sub(r"<[^>]+>", "", page)))
    return "\n".join(texts)


def script_settings(script: str) -> str:
    """The source of Config, Settings and ARTICLE: the settings the script defines, with their defaults."""

    def name(node: ast.stmt) -> str | None:
        if isinstance(node, ast.ClassDef):
            return node.name
        return node.targets[0].id if isinstance(node, ast.Assign) and isinstance(node.targets[0], ast.Name) else None

    nodes = [node for node in ast.parse(script).body if name(node) in ("Config", "Settings", "ARTICLE")]
    assert len(nodes) == 3
    return "\n".join(ast.get_source_segment(script, node) for node in nodes)


def unfound(text: str, found: set[Decimal], found_in_code: set[Decimal]) -> list[Number]:
    """The numbers of a markdown text not found in `found` (in code: nor in `found_in_code`) and not allowed."""
    return [
        n
        for n in prose_numbers(text)
        if n.value not in found and not (n.in_code and n.value in found_in_code) and not allowed(text, n)
    ]


def notebook_prose(cells) -> list[tuple[int, str, set[Decimal]]]:
    """Each markdown cell (its index, its text) with the numbers of the code cells above it: sources and outputs."""
    prose, above = [], set()
    for index, cell in enumerate(cells):
        if cell.cell_type == "code":
            above = above | values_in(cell.source) | values_in(output_text(cell))
        elif cell.cell_type == "markdown":
            prose.append((index, cell.source, above))
    return prose


def notebook_problems(cells, script: str) -> list[Problem]:
    in_script = values_in(script)
    return [
        Problem(f"cell {index}", text[n.start : n.end], words_around(text, n.start))
        for index, text, above in notebook_prose(cells)
        for n in unfound(text, above, in_script)
    ]


def learner_part(readme: str) -> str:
    assert LEARNER_PART_ENDS in readme, f"the README's learner part ends at {LEARNER_PART_ENDS.strip()!r}"
    return readme[: readme.index(LEARNER_PART_ENDS) + 1]


def readme_found(cells, script: str) -> tuple[set[Decimal], set[Decimal]]:
    """What the README's learner part may state: any output of the notebook, and the settings the script defines;
    in code, any number of the script too."""
    shown = set().union(*(values_in(output_text(cell)) for cell in cells if cell.cell_type == "code"))
    return shown | values_in(script_settings(script)), values_in(script)


def readme_problems(readme: str, cells, script: str) -> list[Problem]:
    text = learner_part(readme)
    return [
        Problem(
            f"README line {text.count(chr(10), 0, n.start) + 1}", text[n.start : n.end], words_around(text, n.start)
        )
        for n in unfound(text, *readme_found(cells, script))
    ]


def report(problems: list[Problem], where: str) -> str:
    return (
        f"{len(problems)} numbers of the prose are in no {where} (nor ALLOWED): correct the prose, show the number "
        "in an output, or (if it needs none) allow it with its reason:\n" + "\n".join(map(str, problems))
    )


def test_the_notebooks_prose_states_only_numbers_its_outputs_show():
    cells = nbformat.read(NOTEBOOK, as_version=4).cells
    problems = notebook_problems(cells, SCRIPT.read_text())
    assert not problems, report(problems, "output or source of a code cell above it")


def test_the_readmes_learner_part_states_only_numbers_the_notebook_or_the_script_shows():
    cells = nbformat.read(NOTEBOOK, as_version=4).cells
    problems = readme_problems(README.read_text(), cells, SCRIPT.read_text())
    assert not problems, report(problems, "output of the notebook, nor setting of the script")


def test_what_counts_as_a_number():
    def numbers(text: str) -> list[str]:
        return [text[n.start : n.end] for n in prose_numbers(text)]

    assert numbers("17,720 env steps; 688 µs, 46%, -100, −1, +1, ±4.8, 1e-3, 0.050, 10_000 and 1.96x") == [
        "17,720", "688", "46", "-100", "−1", "+1", "4.8", "1e-3", "0.050", "10_000", "1.96",
    ]  # fmt: skip
    assert values_in("1e-3 0.050 17,720") == {Decimal("0.001"), Decimal("0.05"), Decimal(17720)}
    assert 17 not in values_in("env step 17720") and values_in("seeds 0-9") == {0, 9}
    names = "CartPole-v1, float32, x86_64, episode_0137.keras, box2d==2.3.10, 2D, [text](plots/a1.png), [^3]"
    labels = "## 9. The loop\n\n1. **Sitting 1**: §1-§9, sections 5 and 6, Part 2, experiments 2 and 4, exercise 1"
    assert numbers(names) == numbers(labels) == []
    assert [n.in_code for n in prose_numbers("run `--total-steps 4000` for 4000 steps")] == [True, False]


def test_every_allowance_is_still_in_the_prose_and_names_a_number():
    """An entry whose phrase the prose no longer holds, or that holds no number, is a blanket pass: remove it."""
    cells = nbformat.read(NOTEBOOK, as_version=4).cells
    prose = "\n\n".join(
        [*(cell.source for cell in cells if cell.cell_type == "markdown"), learner_part(README.read_text())]
    )
    assert [phrase for phrase in ALLOWED if not phrase_pattern(phrase).search(prose)] == []
    assert [phrase for phrase in ALLOWED if not prose_numbers(phrase)] == []


def unused_number(*texts: str) -> str:
    """A number, written with a thousands separator, whose value none of `texts` holds."""
    held = set().union(*map(values_in, texts))
    return next(f"{n:,}.7" for n in range(4321, 10**6, 7) if Decimal(f"{n}.7") not in held)


def a_passing_number(text: str, failing: list[Number]) -> Number | None:
    """The first number of prose (not code) of three characters or more that passes today: the one to change."""
    passing = (n for n in prose_numbers(text) if n.end - n.start >= 3 and not n.in_code and n not in failing)
    return next((n for n in passing if not allowed(text, n)), None)


def places(problems: list[Problem]) -> list[tuple[str, str]]:
    return sorted((p.where, p.number) for p in problems)


def test_a_changed_number_in_the_notebooks_prose_is_reported():
    """Change a number that passes into one that appears nowhere: the checker names it, its cell and its words."""
    notebook, script = nbformat.read(NOTEBOOK, as_version=4), SCRIPT.read_text()
    fake, in_script = unused_number(nbformat.writes(notebook), script), values_in(script)
    before = notebook_problems(notebook.cells, script)
    index, text, number = next(
        (index, text, number)
        for index, text, above in notebook_prose(notebook.cells)
        for number in [a_passing_number(text, unfound(text, above, in_script))]
        if number
    )
    notebook.cells[index].source = text[: number.start] + fake + text[number.end :]
    after = notebook_problems(notebook.cells, script)
    assert places(after) == sorted([*places(before), (f"cell {index}", fake)])
    (reported,) = [p for p in after if p.number == fake]
    assert fake in reported.words and len(reported.words.split()) > 3


def test_a_changed_number_in_the_readmes_learner_part_is_reported():
    cells, script, readme = nbformat.read(NOTEBOOK, as_version=4).cells, SCRIPT.read_text(), README.read_text()
    fake = unused_number(nbformat.writes(nbformat.read(NOTEBOOK, as_version=4)), script, readme)
    text = learner_part(readme)
    number = a_passing_number(text, unfound(text, *readme_found(cells, script)))
    before = readme_problems(readme, cells, script)
    after = readme_problems(readme[: number.start] + fake + readme[number.end :], cells, script)
    line = f"README line {text.count(chr(10), 0, number.start) + 1}"
    assert places(after) == sorted([*places(before), (line, fake)])
    (reported,) = [p for p in after if p.number == fake]
    assert fake in reported.words and len(reported.words.split()) > 3
