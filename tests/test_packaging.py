"""The install files agree with each other and with the README's two commands."""

import re
import tomllib
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]


def _requirement(spec: str) -> tuple[str, str]:
    name, version = re.match(r"^\s*([A-Za-z0-9_.\-]+)\s*(.*?)\s*$", spec).groups()
    # conda writes an exact pin with one '=', pip with two
    version = re.sub(r"^=(?!=)", "==", version.replace(" ", ""))
    return name.lower().replace("_", "-"), version


def test_environment_yml_and_pyproject_list_the_same_dependencies():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    wanted = dict(map(_requirement, project["dependencies"] + project["optional-dependencies"]["test"]))
    env = yaml.safe_load((ROOT / "environment.yml").read_text())
    listed = {}
    for dep in env["dependencies"]:
        if isinstance(dep, dict):
            listed.update(_requirement(d) for d in dep["pip"] if not d.startswith("-e"))
        elif dep != "pip" and not dep.startswith("python="):
            listed.update([_requirement(dep)])
    assert listed == wanted
    assert "python=3.11" in env["dependencies"]


def test_torch_is_pinned_everywhere():
    assert '"torch==2.13.0"' in (ROOT / "pyproject.toml").read_text()
    assert "torch==2.13.0" in (ROOT / "environment.yml").read_text()
    assert "pip install --quiet torch==2.13.0" in (ROOT / "Makefile").read_text()


def test_readme_commands_exist_and_ci_runs_the_test_command():
    readme = (ROOT / "README.md").read_text()
    makefile = (ROOT / "Makefile").read_text()
    for command in ("make lab", "make test"):
        assert command in readme
        assert re.search(rf"^{command.split()[1]}:", makefile, re.M)
    ci = (ROOT / ".ci" / "run").read_text()
    assert re.search(r"^make test$", ci, re.M)
    # the oracles and the browser cannot be silently skipped in CI
    assert re.search(r"^export .*DSM_REQUIRE_BROWSER=1", ci, re.M) and re.search(r"^export .*DSM_REQUIRE_IGL=1", ci, re.M)
    lab = re.search(r"^lab:.*\n\t(.*)$", makefile, re.M).group(1)
    assert "127.0.0.1" in lab and "token" not in lab.lower()  # keeps token auth, localhost only


def test_the_dsm_lite_command_is_declared_and_runs():
    import pytest

    from dsm_lite.cli import main
    project = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())
    assert project["project"]["scripts"] == {"dsm-lite": "dsm_lite.cli:main"}
    with pytest.raises(SystemExit) as exit_:
        main(["--help"])
    assert exit_.value.code == 0
