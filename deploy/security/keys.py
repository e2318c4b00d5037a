"""``adpdock keys init DIR [--tls]``: the credentials of a secure deployment, each file readable by its owner only.

For every process that joins the bus (the roles of ``deploy/security/roles.py``): a random password
(``<name>.password``) and the router's list of them (``router.usrpwd``). With ``--tls``, also a certificate
authority (``ca.pem``, its key ``ca.key``) and, signed by it, a key and certificate per process (``<name>.key``,
``<name>.pem``, common name = the process's name) and one for the router (valid for localhost and 127.0.0.1),
made with openssl.
"""

from __future__ import annotations

import os
import secrets
import shutil
import subprocess
from pathlib import Path

from deploy.run.netns import MAX_HOSTS, SUBNET
from deploy.security.roles import ROLES, Keys

CERT_DAYS = 365


class KeysError(ValueError):
    """Credentials that cannot be made as asked; the text says what to change."""


def write_private(path: Path, text: str) -> None:
    """A new file only its owner can read (never over an existing one)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(text)


def init(root: Path, *, tls: bool, names: tuple[str, ...] = tuple(ROLES)) -> Keys:
    keys = Keys(root)
    if root.exists() and any(root.iterdir()):
        raise KeysError(f"{root} is not empty; give an empty or new folder (credentials are never overwritten)")
    if tls and shutil.which("openssl") is None:
        raise KeysError("--tls needs openssl on the PATH (Debian package openssl)")
    root.mkdir(parents=True, exist_ok=True)
    root.chmod(0o700)
    passwords = {name: secrets.token_urlsafe(24) for name in names}
    for name, password in passwords.items():
        write_private(keys.password_file(name), password + "\n")
    write_private(keys.dictionary, "".join(f"{name}:{pw}\n" for name, pw in passwords.items()))
    if tls:
        _certificates(keys, names)
    return keys


def _openssl(*args: str) -> None:
    proc = subprocess.run(["openssl", *args], capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise KeysError(f"openssl {args[0]} failed: {proc.stderr.strip().splitlines()[-1:]}")


def _names(name: str) -> str:
    """The names a certificate is valid for: the router's are loopback and its end of every namespace's veth
    (deploy/run/netns.py), so that a client checks it whichever way it reaches the router."""
    if name != "router":
        return f"DNS:{name},IP:127.0.0.1"
    return ",".join(["DNS:localhost", "IP:127.0.0.1", *(f"IP:{SUBNET}.{i}.1" for i in range(1, MAX_HOSTS + 1))])


def _certificates(keys: Keys, names: tuple[str, ...]) -> None:
    old = os.umask(0o077)  # every key and certificate 0600
    try:
        ca_key = keys.root / "ca.key"
        _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
                 "-keyout", str(ca_key), "-out", str(keys.ca), "-days", str(CERT_DAYS), "-subj", "/CN=adpdock CA",
                 "-addext", "basicConstraints=critical,CA:TRUE", "-addext", "keyUsage=critical,keyCertSign,cRLSign")
        for name in ("router", *names):
            csr = keys.root / f"{name}.csr"
            ext = keys.root / f"{name}.ext"
            _openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
                     "-keyout", str(keys.private_key(name)), "-out", str(csr), "-subj", f"/CN={name}")
            ext.write_text("basicConstraints=CA:FALSE\nkeyUsage=critical,digitalSignature,keyEncipherment\n"
                           "extendedKeyUsage=serverAuth,clientAuth\n"
                           f"subjectAltName={_names(name)}\n")
            _openssl("x509", "-req", "-in", str(csr), "-CA", str(keys.ca), "-CAkey", str(ca_key), "-CAcreateserial",
                     "-out", str(keys.cert(name)), "-days", str(CERT_DAYS), "-extfile", str(ext))
            csr.unlink()
            ext.unlink()
        (keys.root / "ca.srl").unlink(missing_ok=True)
    finally:
        os.umask(old)
