"""``adpdock units DIR [--python PATH]``: systemd unit templates for a flight computer, one per process.

``adpdock-<service>@.service`` (the instance is the vehicle id) for the router and every service, and
``adpdock@.target`` that starts a vehicle's flight services. They are rendered from
``deploy/systemd/adpdock-service@.service.in`` with this checkout and an interpreter, and read their Zenoh and
service configurations from ``/etc/adpdock/<vehicle>/``. Restart policy and hardening are in the template.
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

from deploy import DEPLOY, ROOT
from deploy.run.launcher import MODULES

HERE = DEPLOY / "systemd"


def render(out: Path, python: str = sys.executable) -> list[Path]:
    template = (HERE / "adpdock-service@.service.in").read_text()
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for service, module in {"router": "deploy.run.router", **MODULES}.items():
        text = (template.replace("@SERVICE@", service).replace("@MODULE@", module).replace("@PYTHON@", python)
                .replace("@ROOT@", str(ROOT)).replace("@AFTER@", "" if service == "router" else
                                                      "adpdock-router@%i.service"))
        if service == "router":  # the router takes only its Zenoh configuration
            text = text.replace(f" --vehicle %i --zenoh-config /etc/adpdock/%i/zenoh/{service}.json5 "
                                f"--config /etc/adpdock/%i/{service}.json",
                                " --config /etc/adpdock/%i/zenoh/router.json5")
        path = out / f"adpdock-{service}@.service"
        path.write_text(text)
        written.append(path)
    for name in ("adpdock@.target", "adpdock.env.example"):
        shutil.copy(HERE / name, out / name)
        written.append(out / name)
    return written
