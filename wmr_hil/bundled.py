"""Files that ship inside the package: the example scenarios and the commented robot config.

In a checkout they are ``examples/*.toml`` and ``deploy/wmr-hil.toml``; installed, the same files are
the package data of ``wmr_hil.examples`` and ``wmr_hil.deploy`` (pyproject's package-dir), so README's
commands work from a wheel too: ``wmr-hil demo --scenario polar_fov`` names a bundled example.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from wmr_hil.errors import ConfigError


def example_names() -> list[str]:
    """The bundled scenarios' names (file names without ``.toml``), sorted."""
    folder = resources.files("wmr_hil.examples")
    return sorted(p.name.removesuffix(".toml") for p in folder.iterdir() if p.name.endswith(".toml"))


def example_path(name: str) -> Path:
    """The bundled scenario ``name`` (``polar_fov`` finds ``demo_polar_fov.toml``); ConfigError if none."""
    stem = name.removesuffix(".toml")
    names = example_names()
    for candidate in (stem, f"demo_{stem}"):
        if candidate in names:
            return Path(str(resources.files("wmr_hil.examples").joinpath(f"{candidate}.toml")))
    raise ConfigError(f"no scenario file {name!r} and no bundled scenario of that name; bundled: {', '.join(names)}")


def resolve_scenario(arg: str) -> Path:
    """A scenario argument as a path: an existing file as given, else the bundled example of that name."""
    path = Path(arg)
    if path.is_file() or (path.suffix == ".toml" and ("/" in arg or path.exists())):
        return path
    return example_path(arg)


def robot_config_path() -> Path:
    """The commented robot config with every default (``deploy/wmr-hil.toml``)."""
    return Path(str(resources.files("wmr_hil.deploy").joinpath("wmr-hil.toml")))
