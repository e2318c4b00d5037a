"""Each process's ROLE (its spec.py) is the one statement of what it does on the bus: a node refuses to declare
what its role does not name, and the README's access-control table says the same as the code."""

from __future__ import annotations

from bus_schema.messages import Role
from bus_schema.runtime import covers
from deploy.security.roles import ROLES
from tests.support import ROOT

README = ROOT / "README.md"


def readme_roles() -> dict[str, Role]:
    """The README's access-control table, row by row."""
    lines = README.read_text(encoding="utf-8").splitlines()
    start = lines.index("| process | puts | subscribes | serves | asks |")
    roles = {}
    for line in lines[start + 2:]:
        if not line.startswith("|"):
            break
        name, *cells = (c.strip() for c in line.strip("|").split("|"))
        streams = [() if c in ("", "—") else ("**",) if c == "everything" else tuple(x.strip() for x in c.split(","))
                   for c in cells]
        roles[name.split(" ")[0]] = Role(*streams)
    return roles


def test_readme_table_is_the_code():
    assert readme_roles() == ROLES


def test_patterns_cover_what_they_name():
    assert covers("heartbeat/*", "heartbeat/plant") and covers("**", "learner/status") and covers("gains", "gains")
    assert not covers("heartbeat/*", "heartbeat/a/b") and not covers("gains", "gainsx") and not covers("learner/*", "x")
