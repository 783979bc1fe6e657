"""deploy/wmr-hil.toml's commented-out tables ([teach], [view]) say the code's defaults.

A commented table is the documentation a robot's operator reads; uncommented as shipped it must be
accepted and give exactly the built-in defaults, or the file says something the code does not do.
"""

from __future__ import annotations

import dataclasses
import re
import tomllib
from pathlib import Path

import pytest

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"


def commented_table(name: str) -> dict[str, object]:
    """The keys of the commented ``# [name]`` table: its ``# key = value`` lines up to the next blank line."""
    lines = (DEPLOY / "wmr-hil.toml").read_text().splitlines()
    start = lines.index(f"# [{name}]")
    body = []
    for line in lines[start + 1 :]:
        m = re.match(r"# (\w+ = .*?)(\s+#.*)?$", line)
        if not m:
            break
        body.append(m.group(1))
    assert body, f"# [{name}] has no commented keys"
    return tomllib.loads("\n".join(body))


def _view_settings() -> type:
    pytest.importorskip("foxglove")
    from wmr_hil.nodes.view import ViewSettings

    return ViewSettings


def _teach_settings() -> type:
    from wmr_hil.teach import BaselineSettings

    return BaselineSettings


# [base.agilex]'s is tests/drivers/test_agilex.py's.
@pytest.mark.parametrize("name, settings", [("teach", _teach_settings), ("view", _view_settings)])
def test_a_commented_table_lists_every_key_with_its_default(name: str, settings) -> None:
    cls = settings()
    table = commented_table(name)
    fields = {f.name: f.default for f in dataclasses.fields(cls)}
    assert set(table) == set(fields), f"[{name}] keys differ from {cls.__name__}'s"
    assert cls(**table) == cls(), f"[{name}]'s commented values are not {cls.__name__}'s defaults"
