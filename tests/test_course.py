"""The course stands on its own (issue 9): no reference outside the repo, relative links that
resolve (JupyterLab opens them from the repo root, `make lab`), lesson and exercise
cross-references written as links, and a measured running time in every lesson."""
import importlib.util
import json
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LESSONS = sorted((ROOT / "notebooks").glob("[0-9][0-9]_*.ipynb"))
NOTEBOOKS = LESSONS + sorted((ROOT / "exercises").glob("*.ipynb")) + sorted((ROOT / "solutions").glob("*.ipynb"))
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")
TIME = re.compile(r"\*\*Running time:\*\* (\d+(\.\d+)?) min at the `lesson` budget")


def markdown(path: Path) -> list[str]:
    if path.suffix == ".md":
        return [path.read_text()]
    cells = json.loads(path.read_text())["cells"]
    return ["".join(c["source"]) for c in cells if c["cell_type"] == "markdown"]


def rel(path: Path) -> str:
    return str(path.relative_to(ROOT))


@pytest.mark.parametrize("path", NOTEBOOKS + DOCS + sorted((ROOT / "minivitrl").rglob("*.py")), ids=rel)
def test_nothing_points_outside_the_repo(path):
    text = path.read_text()
    assert not re.search(r"shared/(paper|PITFALLS)", text), \
        f"{rel(path)} cites ../shared/, which a learner's clone does not have: cite docs/paper-notes.md or docs/pitfalls.md"


@pytest.mark.parametrize("path", NOTEBOOKS + DOCS, ids=rel)
def test_relative_links_resolve(path):
    for text in markdown(path):
        for target in LINK.findall(text):
            if re.match(r"[a-z]+:|#", target):
                continue
            file = (path.parent / target.split("#")[0]).resolve()
            assert file.exists(), f"{rel(path)} links to {target}, which does not exist"
            assert ROOT in file.parents, f"{rel(path)} links to {target}, outside the repo (make lab's root)"


@pytest.mark.parametrize("path", LESSONS, ids=rel)
def test_lesson_and_exercise_mentions_are_links(path):
    own = path.name[:2]
    others = {p.name[:2] for p in LESSONS} - {own}
    for text in markdown(path):
        bare = LINK.sub("", text)                              # what is left outside links
        for n in re.findall(r"\b[Ll]esson (\d\d)\b", bare):
            assert n not in others, f"{rel(path)}: 'lesson {n}' is not a link to its notebook"
        assert not re.search(r"exercises/\d\d_\w+\.ipynb", bare), f"{rel(path)}: an exercise path that is not a link"


@pytest.mark.parametrize("path", LESSONS, ids=rel)
def test_each_lesson_states_its_running_time_at_the_lesson_budget(path):
    first = markdown(path)[0]
    assert len(TIME.findall(first)) == 1, f"{rel(path)}: its first cell should say '**Running time:** N min at the `lesson` budget'"


def test_the_lesson_runner_writes_a_line_the_course_accepts():
    spec = importlib.util.spec_from_file_location("run_lessons", ROOT / "tools" / "run_lessons.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    text = "intro\n\n**Running time:** 0.2 min at the `lesson` budget on (old)."
    new = tool.LINE.sub(tool.time_line(12.34, 3.0), text)
    assert TIME.search(new).group(1) == "12.3" and "shared with other jobs, load 3.0" in new
    assert new.startswith("intro\n\n") and "(old)" not in new


def test_make_lab_opens_the_repo_root():
    makefile = (ROOT / "Makefile").read_text()
    recipe = re.search(r"^lab:.*\n((?:\t.*\n)+)", makefile, re.M).group(1)
    assert '--ServerApp.root_dir="$(CURDIR)"' in recipe and "lab notebooks" not in recipe
