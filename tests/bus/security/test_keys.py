"""`adpdock keys init` and the --secure command line: files readable by their owner only, certificates that verify
against the CA, and one-sentence usage errors with exit code 2."""

from __future__ import annotations

import subprocess

from deploy.security.roles import ROLES, acl
from tests.conftest import run_cli
from tests.support import ROOT


def test_keys_init_makes_owner_only_credentials_and_certificates_that_verify(tmp_path):
    root = tmp_path / "keys"
    proc = run_cli("keys", "init", str(root), "--tls")
    assert proc.returncode == 0, proc.stderr
    files = {p.name: p.stat().st_mode & 0o777 for p in root.iterdir()}
    assert set(files.values()) == {0o600} and root.stat().st_mode & 0o777 == 0o700
    for name in ROLES:
        assert {f"{name}.password", f"{name}.key", f"{name}.pem"} <= set(files)
        check = subprocess.run(["openssl", "verify", "-CAfile", str(root / "ca.pem"), str(root / f"{name}.pem")],
                               capture_output=True, text=True, check=False)
        assert check.returncode == 0, check.stderr
    lines = (root / "router.usrpwd").read_text().splitlines()
    assert sorted(line.split(":")[0] for line in lines) == sorted(ROLES)
    assert len({line.split(":")[1] for line in lines}) == len(ROLES)  # a password of its own each
    again = run_cli("keys", "init", str(root))
    assert again.returncode == 2 and "is not empty" in again.stderr and len(again.stderr.strip().splitlines()) == 1


def test_secure_options_are_checked_in_one_sentence(tmp_path):
    for args, message in ((["--tls"], "go with --secure"),
                          (["--secure", "--router", "udp/1.2.3.4:5"], "is not an endpoint"),
                          (["--secure", "--tls", "--router", "tcp/127.0.0.1:7447"], "must be a tls/ endpoint"),
                          (["--secure", "--keys", str(tmp_path)], "holds no credentials")):
        proc = run_cli("run", "docking", *args)
        assert proc.returncode == 2 and message in proc.stderr, (args, proc.stderr)
        assert len(proc.stderr.strip().splitlines()) == 1


def test_the_list_names_only_the_controller_for_thrust_and_only_the_plant_for_the_world():
    rules = acl("deputy")["rules"]

    def who(message: str, flow: str, key: str) -> set[str]:
        return {r["id"].split(":")[0] for r in rules
                if message in r["messages"] and flow in r["flows"] and key in r["key_exprs"]}

    assert who("put", "ingress", "adpdock/deputy/cmd/thrust") == {"controller"}
    for stream in ("sensor", "exostate", "truth", "truth/downlink"):
        assert who("put", "ingress", f"adpdock/deputy/{stream}") == {"plant"}
    assert who("put", "ingress", "adpdock/deputy/gains") == {"learner"}
    # the ground sides that show a simulation: the launcher's session and the Foxglove bridge (and the recorder's **)
    for stream in ("truth", "truth/downlink"):
        assert who("declare_subscriber", "ingress", f"adpdock/deputy/{stream}") == {"ground", "foxglove_bridge"}
    assert who("query", "ingress", "adpdock/deputy/params/set") == {"mavlink_bridge"}


def test_the_documented_zenoh_files_are_the_ones_the_code_writes_and_zenoh_reads_them():
    import zenoh

    from deploy.security.roles import example_configs

    folder = ROOT / "deploy" / "zenoh"
    expected = example_configs()
    assert {p.name for p in folder.glob("*.json5")} == set(expected)
    for name, text in expected.items():
        assert (folder / name).read_text() == text, (
            f"deploy/zenoh/{name} is stale: regenerate with "
            "python -c 'from deploy.security.roles import write_examples; write_examples()'")
        zenoh.Config.from_file(str(folder / name))  # raises if Zenoh cannot read it
