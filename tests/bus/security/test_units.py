"""The systemd unit templates: rendered for this checkout, each instantiated for a vehicle and checked by
systemd-analyze verify where it exists."""

from __future__ import annotations

import shutil
import subprocess

import pytest

from deploy.run.launcher import MODULES
from tests.conftest import run_cli


def test_every_unit_renders_and_verifies(tmp_path):
    out = tmp_path / "units"
    proc = run_cli("units", str(out))
    assert proc.returncode == 0, proc.stderr
    templates = sorted(out.glob("adpdock-*@.service"))
    assert {p.name for p in templates} == {f"adpdock-{s}@.service" for s in ("router", *MODULES)}
    for p in templates:
        text = p.read_text()
        assert "Restart=on-failure" in text and "NoNewPrivileges=yes" in text and "ProtectSystem=strict" in text
        assert "@SERVICE@" not in text and "@PYTHON@" not in text
    if shutil.which("systemd-analyze") is None:
        pytest.skip("systemd-analyze is not installed here: the units were rendered, not verified")
    instances = []
    for p in [*templates, out / "adpdock@.target"]:  # a template is verified as an instance: vehicle "deputy"
        instance = p.with_name(p.name.replace("@.", "@deputy."))
        shutil.copy(p, instance)
        instances.append(str(instance))
    check = subprocess.run(["systemd-analyze", "verify", *instances], capture_output=True, text=True, check=False)
    assert check.returncode == 0 and not check.stderr.strip(), check.stderr
