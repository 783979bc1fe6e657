"""What gets installed: one wmr_hil namespace (pyproject's package-dir), bundled files reachable."""

import subprocess
import sys
import tomllib
from pathlib import Path

from wmr_hil import __version__
from wmr_hil.bundled import example_names, example_path, resolve_scenario, robot_config_path

ROOT = Path(__file__).resolve().parents[1]


def _packages_in_tree() -> set[str]:
    """Every folder with an __init__.py under the installed roots, as its installed dotted name."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    dirs = project["tool"]["setuptools"]["package-dir"]
    roots = {"wmr_hil": ROOT / "wmr_hil", **{name: ROOT / path for name, path in dirs.items()}}
    found = set()
    for name, folder in roots.items():
        for init in folder.rglob("__init__.py"):
            rel = init.parent.relative_to(folder).parts
            found.add(".".join((name, *rel)))
    return found


def test_every_package_is_listed_and_under_wmr_hil():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    listed = set(project["tool"]["setuptools"]["packages"])
    assert all(p == "wmr_hil" or p.startswith("wmr_hil.") for p in listed)
    assert listed == _packages_in_tree()
    assert "bench" not in listed  # the speed benchmarks stay in the checkout
    entry = project["project"]["entry-points"]["can.interface"]["zenoh"]
    assert entry.startswith("wmr_hil.drivers.")


def test_bundled_examples_and_robot_config():
    assert {"default", "demo_fang2002", "demo_polar_fov"} <= set(example_names())
    assert example_path("polar_fov").name == "demo_polar_fov.toml"
    assert resolve_scenario("default") == example_path("default")
    assert robot_config_path().read_text().startswith("#")


def test_version():
    out = subprocess.run([sys.executable, "-m", "wmr_hil.cli", "--version"], capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.strip() == f"wmr-hil {__version__}"
