"""The suites match the paper's appendix tables ("Evaluation Task Details"), parsed from the tex.

The tables come from tests/data/paper_task_tables.tex, a verbatim excerpt of the paper, so
the check runs on any clone; where the paper itself is at hand, the excerpt is checked
against it too."""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest

from sim_client.suites import SUITES, SuiteError, get_suite, get_task, parse_task_list

REPO = Path(__file__).resolve().parents[1]
PAPER_CANDIDATES = [
    Path(os.environ.get("TAIL_PAPER_TEX", "")),
    REPO.parent / "shared" / "seed" / "tail_paper.tex",
]
EXCERPT = REPO / "tests" / "data" / "paper_task_tables.tex"

# Paper table labels (first column) -> our suite names.
PAPER_LABELS = {
    "Kitchen": "kitchen",
    "Long-horizon": "libero_10",
    "Spatial": "spatial",
    "Goal": "goal",
    "Object": "object",
    "Living Room": "living_room",
    "Study Room": "study_room",
}


def _paper_text() -> str:
    for p in PAPER_CANDIDATES:
        if str(p) not in ("", ".") and p.is_file():
            return p.read_text()
    pytest.skip("paper tex not found (set TAIL_PAPER_TEX): the excerpt cannot be compared with it here")


def _excerpt_section() -> str:
    """The excerpt without its % header lines."""
    return "".join(l for l in EXCERPT.read_text().splitlines(keepends=True) if not l.startswith("% "))


def parse_paper_tables(tex: str) -> dict[str, list[str]]:
    """Suite -> instructions in table order, from the 'Evaluation Task Details' appendix.

    Each tabularx row is `label & instruction \\\\`; `\\hline` separates suites. A suite's
    label appears on one of its rows (not necessarily the first), so rows are grouped
    by hline blocks and the block is named by whichever known label it contains.
    """
    start = tex.index(r"\section{Evaluation Task Details}")
    section = tex[start:]
    tables: dict[str, list[str]] = {}
    for body in re.findall(r"\\begin\{tabularx\}.*?\n(.*?)\\end\{tabularx\}", section, re.S):
        for block in body.split(r"\hline"):
            rows = [r.strip() for r in block.split(r"\\") if "&" in r]
            if not rows or any(r"\textbf{Task Suite}" in r for r in rows):
                continue
            label_text = " ".join(r.split("&", 1)[0] for r in rows)
            names = [s for lab, s in PAPER_LABELS.items() if lab in label_text]
            assert len(names) == 1, f"cannot name block with labels {label_text!r}"
            tables[names[0]] = [r.split("&", 1)[1].strip() for r in rows]
    return tables


def test_excerpt_is_the_papers_text():
    tex = _paper_text()
    start = tex.index(r"\section{Evaluation Task Details}")
    assert tex[start:tex.index(r"\end{document}", start)].rstrip() + "\n" == _excerpt_section()


def test_every_suite_matches_paper_tables():
    tables = parse_paper_tables(_excerpt_section())
    assert set(tables) == set(SUITES)
    for name in SUITES:
        suite = get_suite(name)
        ours = [t.language for t in suite.tasks]
        assert ours == tables[name], f"suite {name} differs from the paper"


def test_suite_sizes_and_files():
    sizes = {"kitchen": 40, "libero_10": 10}
    for name in SUITES:
        suite = get_suite(name)
        assert len(suite.tasks) == sizes.get(name, 8)
        assert 0 < suite.max_steps <= 500
        for i, t in enumerate(suite.tasks):
            assert t.index == i and t.suite == name
            assert os.path.isfile(t.bddl_file), t.bddl_file
            assert os.path.isfile(t.init_states_file), t.init_states_file


def test_libero_indices_follow_design():
    assert [t.libero_index for t in get_suite("kitchen").tasks] == list(range(40))
    assert [t.libero_index for t in get_suite("living_room").tasks] == list(range(50, 58))
    assert [t.libero_index for t in get_suite("study_room").tasks] == list(range(80, 88))
    assert {t.libero_suite for t in get_suite("goal").tasks} == {"libero_goal"}


def test_init_states_are_fifty_numeric_rows():
    states = get_task("spatial", 0).init_states()
    assert states.ndim == 2 and states.shape[0] == 50


def test_bad_input_raises_one_line_errors():
    with pytest.raises(SuiteError, match="unknown suite"):
        get_suite("nope")
    with pytest.raises(SuiteError, match="tasks 0-7"):
        get_task("spatial", 8)
    assert parse_task_list("spatial", "0,3,5-6") == [0, 3, 5, 6]
    assert parse_task_list("goal", None) == list(range(8))
    with pytest.raises(SuiteError):
        parse_task_list("spatial", "x")
