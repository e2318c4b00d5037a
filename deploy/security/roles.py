"""Who may say what on the bus: the roles, the router's access-control list, and each process's Zenoh settings.

``adpdock run --secure`` puts a router between the processes. Every process is a Zenoh client of it with its own
user name and password (``transport/auth/usrpwd``), and with ``--tls`` its own certificate (mutual TLS). The
router checks every message against an access-control list built from :data:`ROLES`, denying whatever a role
does not name. So only the controller can put a thrust command, only the plant can put sensor, exostate and
truth, no flight service can subscribe to truth, only the learner can put gains, and the ground side (the MAVLink
bridge, the recorder, the launcher's own session) reads, writing only through the parameter store and the
controller's operator-command query. The functions build dictionaries that become Zenoh JSON5 (``client_settings``
reads the process's password file; nothing else here touches the disk but ``write_examples``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bus_schema.messages import Role, key
from bus_schema.runtime import COMMON_PUBLISHES
from deploy import DEPLOY
from services.abort_monitor import spec as abort_monitor_spec
from services.controller import spec as controller_spec
from services.estimator import spec as estimator_spec
from services.foxglove_bridge import spec as foxglove_spec
from services.learner import spec as learner_spec
from services.mavlink_bridge import spec as bridge_spec
from services.params import spec as params_spec
from services.recorder import spec as recorder_spec
from sim_bridge.plant import spec as plant_spec

# Each process's role is declared in its spec.py; the launcher's ground session only watches the run.
GROUND = Role(subscribes=("truth", "truth/downlink", "estimate", "controller/mode", "gains", "learner/status",
                          "learner/trace", "events", "heartbeat/*"))
ROLES: dict[str, Role] = {
    **{spec.SERVICE: spec.ROLE for spec in (plant_spec, params_spec, estimator_spec, controller_spec, learner_spec,
                                            abort_monitor_spec, bridge_spec, recorder_spec, foxglove_spec)},
    "ground": GROUND,
}


def acl(vehicle: str, roles: dict[str, Role] = ROLES) -> dict[str, Any]:
    """The router's ``access_control`` section: default deny, one allow-rule per (role, kind of message)."""
    rules: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []

    def rule(name: str, what: str, messages: list[str], flows: list[str], streams: tuple[str, ...]) -> str:
        rid = f"{name}: {what}"
        rules.append({"id": rid, "permission": "allow", "messages": messages, "flows": flows,
                      "key_exprs": [key(vehicle, s) for s in streams]})
        return rid

    for name, r in roles.items():
        ids = [
            # liveliness: its own token; asking who else is alive (answered from the tokens the router forwards:
            # measured, a liveliness query is answered only when the tokens may go out to the asker)
            rule(name, "liveliness", ["liveliness_token"], ["ingress"], (f"alive/{name}",)),
            rule(name, "who is alive", ["liveliness_query"], ["ingress"], ("alive/*",)),
            rule(name, "sees the living", ["liveliness_token"], ["egress"], ("alive/*",)),
            rule(name, "publishes", ["put"], ["ingress"], (*COMMON_PUBLISHES, f"heartbeat/{name}", *r.publishes)),
        ]
        if r.subscribes:
            ids.append(rule(name, "subscribes", ["declare_subscriber"], ["ingress"], r.subscribes))
            ids.append(rule(name, "hears", ["put"], ["egress"], r.subscribes))
        if r.serves:
            ids.append(rule(name, "serves", ["declare_queryable", "reply"], ["ingress"], r.serves))
            ids.append(rule(name, "is asked", ["query"], ["egress"], r.serves))
        if r.asks:
            ids.append(rule(name, "asks", ["query"], ["ingress"], r.asks))
            ids.append(rule(name, "is answered", ["reply"], ["egress"], r.asks))
        policies.append({"id": name, "rules": ids, "subjects": [name]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": [{"id": name, "usernames": [name]} for name in roles], "policies": policies}


@dataclass(frozen=True)
class Keys:
    """Where ``adpdock keys init DIR`` put a deployment's credentials."""

    root: Path

    def password_file(self, name: str) -> Path:
        return self.root / f"{name}.password"

    @property
    def dictionary(self) -> Path:  # the router's user:password list
        return self.root / "router.usrpwd"

    @property
    def ca(self) -> Path:
        return self.root / "ca.pem"

    def cert(self, name: str) -> Path:
        return self.root / f"{name}.pem"

    def private_key(self, name: str) -> Path:
        return self.root / f"{name}.key"

    @property
    def tls(self) -> bool:
        return self.ca.exists()


def router_settings(keys: Keys, listen: str, vehicle: str, *, with_acl: bool = True) -> dict[str, Any]:
    """The router's Zenoh settings (key path → value): listen, authenticate every client, check every message."""
    settings: dict[str, Any] = {
        "mode": "router", "listen/endpoints": [listen], "connect/endpoints": [],
        "scouting/multicast/enabled": False,
        "transport/auth/usrpwd/dictionary_file": str(keys.dictionary),
    }
    if with_acl:
        settings["access_control"] = acl(vehicle)
    if listen.startswith("tls/"):
        settings.update({
            "transport/link/tls/root_ca_certificate": str(keys.ca),
            "transport/link/tls/listen_private_key": str(keys.private_key("router")),
            "transport/link/tls/listen_certificate": str(keys.cert("router")),
            "transport/link/tls/enable_mtls": True,
        })
    return settings


def client_settings(keys: Keys, name: str, router: str) -> dict[str, Any]:
    """A process's Zenoh settings as a client of the router, with its own credentials."""
    return _client_settings(keys, name, router, password=keys.password_file(name).read_text().strip())


def _client_settings(keys: Keys, name: str, router: str, *, password: str) -> dict[str, Any]:
    settings: dict[str, Any] = {
        "mode": "client", "connect/endpoints": [router], "listen/endpoints": [],
        "scouting/multicast/enabled": False,
        "transport/auth/usrpwd/user": name, "transport/auth/usrpwd/password": password,
    }
    if router.startswith("tls/"):
        settings.update({
            "transport/link/tls/root_ca_certificate": str(keys.ca),
            "transport/link/tls/connect_private_key": str(keys.private_key(name)),
            "transport/link/tls/connect_certificate": str(keys.cert(name)),
            "transport/link/tls/enable_mtls": True,
        })
    return settings


def zenoh_file(settings: dict[str, Any]) -> str:
    """Settings (key path → value) as a Zenoh configuration file (JSON5 is a superset of JSON)."""
    tree: dict[str, Any] = {}
    for path, value in settings.items():
        *parents, leaf = path.split("/")
        node = tree
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return json.dumps(tree, indent=2) + "\n"


EXAMPLE_KEYS = Path("/etc/adpdock/deputy/keys")  # where the example files expect `adpdock keys init` output
EXAMPLE_ROUTER = "tls/192.0.2.1:7447"  # the flight computer's address on the vehicle network (an example)


def example_configs(vehicle: str = "deputy") -> dict[str, str]:
    """The documented Zenoh files of deploy/zenoh/: the router's, one client per process (named as in a run
    folder's zenoh/ and in the systemd units' /etc/adpdock/<vehicle>/zenoh/), and a plain peer's."""
    keys = Keys(EXAMPLE_KEYS)
    files = {"router.json5": zenoh_file(router_settings(keys, "tls/0.0.0.0:7447", vehicle))}
    for name in ROLES:
        settings = {**_client_settings(keys, name, EXAMPLE_ROUTER, password=f"<{name}.password>")}
        files[f"{name}.json5"] = zenoh_file(settings)
    files["peer.json5"] = zenoh_file({"mode": "peer", "listen/endpoints": ["tcp/127.0.0.1:0"],
                                      "connect/endpoints": ["tcp/127.0.0.1:7447"],
                                      "scouting/multicast/enabled": False})
    return files


EXAMPLES = DEPLOY / "zenoh"


def write_examples() -> None:
    """Regenerate deploy/zenoh/ from this module."""
    for name, text in example_configs().items():
        (EXAMPLES / name).write_text(text)
