"""Execute lessons top to bottom and write their measured running time into them (issue 9).

    python tools/run_lessons.py                       # every lesson, at the `lesson` budget
    python tools/run_lessons.py notebooks/04_sac_from_states.ipynb
    python tools/run_lessons.py --budget smoke        # a check only: nothing is saved

Each notebook runs in a fresh kernel whose working folder is a new temporary folder, so
`runs/` starts empty and no earlier run is continued or loaded. At the `lesson` budget the
outputs are saved into the notebook and its "**Running time:**" line is rewritten with the
wall time, the date, and the machine's load when the notebook started (a smoke run's
outputs are never saved as if they were a lesson's).
"""
import argparse
import contextlib
import datetime
import os
import re
import sys
import tempfile
import time
from pathlib import Path

import nbformat
from nbclient import NotebookClient

ROOT = Path(__file__).resolve().parents[1]
LINE = re.compile(r"\*\*Running time:\*\*[^\n]*")


def time_line(minutes: float, load: float) -> str:
    where = ("an otherwise idle machine" if load < 0.5
             else f"a machine shared with other jobs, load {load:.1f} at the start")
    from minivitrl.utils import machine_info   # after main() has put the repo on the path
    import torch
    m = machine_info()
    cpu = f"{m['cores']}-core {m['cpu']} ({torch.backends.cpu.get_cpu_capability()}, torch {m['torch']})"
    return (f"**Running time:** {minutes:.1f} min at the `lesson` budget on a {cpu} "
            f"(measured {datetime.date.today()}, on {where}); seconds at `MINIVITRL_BUDGET=smoke`.")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("notebooks", nargs="*", type=Path, help="default: notebooks/0*.ipynb")
    parser.add_argument("--budget", choices=("lesson", "smoke"), default="lesson")
    parser.add_argument("--keep", type=Path, help="run in this new folder and keep it (its runs/), "
                        "instead of a temporary one: e.g. to ship a run the lesson made")
    args = parser.parse_args()
    paths = args.notebooks or sorted((ROOT / "notebooks").glob("0*.ipynb"))
    os.environ["MINIVITRL_BUDGET"] = args.budget   # the kernels inherit both
    os.environ["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))
    if args.keep and args.keep.exists():
        sys.exit(f"--keep {args.keep}: the folder exists; give a new one (a lesson starts from an empty runs/)")
    for path in paths:
        nb = nbformat.read(path, as_version=4)
        if not LINE.search(nb.cells[0].source):
            sys.exit(f"{path}: its first cell has no '**Running time:**' line to update")
        load = os.getloadavg()[0]
        with (contextlib.nullcontext(args.keep / path.stem) if args.keep else tempfile.TemporaryDirectory()) as work:
            Path(work).mkdir(parents=True, exist_ok=True)
            start = time.perf_counter()
            NotebookClient(nb, timeout=None, kernel_name="python3", store_widget_state=False,
                           resources={"metadata": {"path": str(work)}}).execute()
            minutes = (time.perf_counter() - start) / 60
        print(f"{path.name}: {minutes:.1f} min at the {args.budget} budget (load {load:.1f} at the start)")
        if args.budget == "lesson":
            nb.cells[0].source = LINE.sub(time_line(minutes, load), nb.cells[0].source)
            nbformat.write(nb, path)


if __name__ == "__main__":
    main()
