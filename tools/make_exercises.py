#!/usr/bin/env python3
"""Generate exercises/NN_*.ipynb from solutions/NN_*.ipynb.

In a solution notebook every answer sits between two lines

    # BEGIN SOLUTION
    ...the answer...
    # END SOLUTION

This script replaces each such region (markers included) by

    # YOUR CODE HERE
    raise NotImplementedError("write my_function")

at the indentation of the `# BEGIN SOLUTION` line, clears every output and execution
count, drops nbconvert's per-cell timing metadata, and writes the result to exercises/.
Everything else (the prompts, the check cells) is copied unchanged, so an exercise can
never drift from its solution: tests/test_exercises.py regenerates the exercises and
compares them byte for byte with the committed files.

    python tools/make_exercises.py           # (re)write exercises/
    python tools/make_exercises.py --check   # exit 1 if exercises/ is out of date
"""
from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

import nbformat

ROOT = Path(__file__).resolve().parents[1]
SOLUTIONS, EXERCISES = ROOT / "solutions", ROOT / "exercises"
BEGIN = re.compile(r"^(?P<indent>[ \t]*)# BEGIN SOLUTION[ \t]*$")
END = re.compile(r"^[ \t]*# END SOLUTION[ \t]*$")
DEF = re.compile(r"^[ \t]*def (?P<name>\w+)\(")


class SolutionRegionError(ValueError):
    """A BEGIN/END SOLUTION pair is missing, nested or reversed."""


def strip_solutions(source: str, where: str = "cell") -> tuple[str, int]:
    """Replace every solution region of one cell's source; returns (new source, regions)."""
    out, inside, regions, function = [], None, 0, None
    for number, line in enumerate(source.split("\n"), start=1):
        if inside is None and (m := DEF.match(line)):
            function = m["name"]
        if m := BEGIN.match(line):
            if inside is not None:
                raise SolutionRegionError(f"{where}, line {number}: BEGIN SOLUTION inside another region")
            inside = m["indent"]
            what = f"write {function}" if function else "write this part"
            out += [f"{inside}# YOUR CODE HERE", f'{inside}raise NotImplementedError("{what}")']
            regions += 1
        elif END.match(line):
            if inside is None:
                raise SolutionRegionError(f"{where}, line {number}: END SOLUTION without BEGIN SOLUTION")
            inside = None
        elif inside is None:
            out.append(line)
    if inside is not None:
        raise SolutionRegionError(f"{where}: BEGIN SOLUTION never closed by END SOLUTION")
    return "\n".join(out), regions


def render_exercise(solution_path: Path) -> str:
    """The exercise notebook, as the exact text to write, for one solution notebook."""
    nb = nbformat.read(solution_path, as_version=4)
    total = 0
    for i, cell in enumerate(nb.cells):
        if cell.cell_type != "code":
            continue
        cell.source, n = strip_solutions(cell.source, f"{solution_path.name}, code cell {i}")
        total += n
        cell.outputs, cell.execution_count = [], None
        cell.metadata.pop("execution", None)
    if total == 0:
        raise SolutionRegionError(f"{solution_path.name} has no # BEGIN SOLUTION region")
    return nbformat.writes(nb) + "\n"


def expected_exercises() -> dict[str, str]:
    """{file name: text} of every exercise notebook, generated from solutions/ now."""
    return {p.name: render_exercise(p) for p in sorted(SOLUTIONS.glob("[0-9][0-9]_*.ipynb"))}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="only report whether exercises/ is up to date")
    args = parser.parse_args(argv)
    expected = expected_exercises()
    current = {p.name: p.read_text() for p in EXERCISES.glob("[0-9][0-9]_*.ipynb")}
    stale = sorted(n for n in expected if current.get(n) != expected[n])
    orphans = sorted(set(current) - set(expected))
    if args.check:
        for name in stale:
            print(f"exercises/{name} is out of date")
        for name in orphans:
            print(f"exercises/{name} has no solutions/{name}")
        if stale or orphans:
            print("run: python tools/make_exercises.py")
            return 1
        print(f"exercises/ is up to date ({len(expected)} notebooks)")
        return 0
    EXERCISES.mkdir(exist_ok=True)
    for name in stale:
        (EXERCISES / name).write_text(expected[name])
        print(f"wrote exercises/{name}")
    for name in orphans:
        (EXERCISES / name).unlink()
        print(f"removed exercises/{name} (no solution)")
    if not stale and not orphans:
        print(f"exercises/ already up to date ({len(expected)} notebooks)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
