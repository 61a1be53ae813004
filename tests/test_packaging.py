"""pyproject.toml, environment.yml, the Makefile and CI agree with each other."""
import re
import tomllib
from importlib import metadata
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

ROOT = Path(__file__).resolve().parents[1]


def pyproject():
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def project_requirements():
    project = pyproject()["project"]
    return [*project["dependencies"], *project["optional-dependencies"]["dev"]]


def env_pip_list_simple(text):
    """The `- pip:` list of environment.yml, without a YAML library."""
    items, in_pip, pip_indent = [], False, None
    for line in text.splitlines():
        stripped = line.split("#", 1)[0].rstrip()
        if not stripped.strip():
            continue
        indent = len(stripped) - len(stripped.lstrip())
        body = stripped.strip()
        if body == "- pip:":
            in_pip, pip_indent = True, indent
            continue
        if in_pip:
            if indent <= pip_indent:
                in_pip = False
            elif body.startswith("- "):
                items.append(body[2:].strip())
    return items


def env_pip_list():
    text = (ROOT / "environment.yml").read_text()
    items = env_pip_list_simple(text)
    try:
        import yaml
    except ImportError:
        return items
    doc = yaml.safe_load(text)
    pip = [d["pip"] for d in doc["dependencies"] if isinstance(d, dict) and "pip" in d]
    assert len(pip) == 1
    assert [str(x) for x in pip[0]] == items  # the simple parser reads what YAML reads
    return items


def as_map(reqs):
    parsed = [Requirement(r) for r in reqs]
    names = [canonicalize_name(r.name) for r in parsed]
    assert len(names) == len(set(names)), f"duplicate requirement in {reqs}"
    return {canonicalize_name(r.name): (r.specifier, frozenset(r.extras), r.marker) for r in parsed}


def test_environment_yml_pip_list_matches_pyproject():
    pip = env_pip_list()
    packages = [x for x in pip if not x.startswith("-")]
    assert "-e ." in pip  # installs the project itself
    assert as_map(packages) == as_map(project_requirements())


def test_environment_python_satisfies_requires_python():
    from packaging.specifiers import SpecifierSet

    m = re.search(r"^\s*-\s*python\s*=\s*([\d.]+)", (ROOT / "environment.yml").read_text(), re.M)
    assert m, "environment.yml pins no python"
    assert Version(m.group(1)) in SpecifierSet(pyproject()["project"]["requires-python"])


def test_installed_packages_satisfy_pyproject():
    for req in map(Requirement, pyproject()["project"]["dependencies"]):
        version = metadata.version(req.name)
        assert req.specifier.contains(version, prereleases=True), (req.name, version, str(req.specifier))


def test_makefile_installs_the_pinned_torch_before_the_project():
    text = (ROOT / "Makefile").read_text()
    m = re.search(r"^TORCH\s*\?=\s*(\S+)\s*$", text, re.M)
    assert m and m.group(1) == "torch==2.13.0"
    recipe = text.split("$(VENV)/.installed:", 1)[1].split("\n\n", 1)[0].splitlines()
    torch_line = next(i for i, l in enumerate(recipe) if "pip install" in l and "$(TORCH)" in l)
    project_line = next(i for i, l in enumerate(recipe) if re.search(r"pip install -e \"?\.\[dev\]", l))
    assert torch_line < project_line
    # The pin satisfies the project's own torch requirement.
    torch_req = next(r for r in map(Requirement, pyproject()["project"]["dependencies"]) if r.name == "torch")
    assert Version("2.13.0") in torch_req.specifier
    # `make test` depends on the setup and runs pytest on tests/.
    test_rule = re.search(r"^test:(.*)\n((?:\t.*\n)+)", text, re.M)
    assert test_rule and "setup" in test_rule.group(1)
    assert re.search(r"-m pytest tests\b", test_rule.group(2))


def test_ci_runs_make_test_at_the_smoke_budget():
    path = ROOT / ".ci" / "run"
    lines = [l.split("#", 1)[0].strip() for l in path.read_text().splitlines()]
    assert "make test" in lines
    assert lines.index("export MINIVITRL_BUDGET=smoke") < lines.index("make test")
    assert path.stat().st_mode & 0o111, ".ci/run must be executable"


def test_console_script_points_at_the_cli():
    target = pyproject()["project"]["scripts"]["minivitrl"]
    module, func = target.split(":")
    import importlib

    assert callable(getattr(importlib.import_module(module), func))


@pytest.mark.parametrize("text, expected", [
    ("name: x\ndependencies:\n  - pip\n  - pip:\n      - a>=1\n      - b  # c\n  - other\n", ["a>=1", "b"]),
    ("dependencies:\n- pip:\n  - q==2\n", ["q==2"]),
])
def test_simple_environment_parser(text, expected):
    assert env_pip_list_simple(text) == expected
