"""Who may talk to the learner: Zenoh user/password authentication and (mutual) TLS.

A service reads its credentials from a JSON file named by ``--security FILE`` (never from the
command line, where ``ps`` shows them; never baked into an image). Fields, all optional:

``user``, ``password`` (or the environment variable ``MINTRL_ZENOH_PASSWORD``),
``dictionary_file`` (listening side: ``user:password`` lines of who may connect),
``root_ca`` (CA certificate that signs the peers' certificates), ``key`` / ``cert`` (this
process's TLS private key and certificate), ``mtls`` (true: the listener demands client
certificates signed by ``root_ca``).

With TLS configured (``root_ca``, ``key``/``cert``) every endpoint a service listens on or
connects to must be ``tls/<host>:<port>`` (a ``tcp/`` one would carry the traffic in the clear,
the security file notwithstanding: refused at start), and a listening learner with ``user``
needs its ``dictionary_file`` (without it, it checks no one's credentials). A process without
credentials can then neither publish transitions nor read params (it does not get a session the
learner routes for). ``deploy/zenoh/make-certs.sh`` makes a CA and certificates for tests and
small clusters.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any

PASSWORD_ENV = "MINTRL_ZENOH_PASSWORD"


@dataclasses.dataclass(frozen=True, kw_only=True)
class Security:
    user: str = ""
    password: str = dataclasses.field(default="", repr=False)
    dictionary_file: str = ""
    root_ca: str = ""
    key: str = ""
    cert: str = ""
    mtls: bool = False

    @classmethod
    def load(cls, path: str | Path | None) -> Security:
        """Read a security file (empty path: no security); unknown keys are an error."""
        if not path:
            return cls()
        try:
            raw: dict[str, Any] = json.loads(Path(path).read_text())
        except OSError as e:
            raise ValueError(f"security file {path}: {e.strerror or e}") from e
        except json.JSONDecodeError as e:
            raise ValueError(f"security file {path} is not JSON: {e}") from e
        if not isinstance(raw, dict):
            raise ValueError(f"security file {path} must hold a JSON object")
        sec = cls(**_checked(raw, path))
        if sec.user and not sec.password and os.environ.get(PASSWORD_ENV):
            sec = dataclasses.replace(sec, password=os.environ[PASSWORD_ENV])
        for name in ("dictionary_file", "root_ca", "key", "cert"):
            value = getattr(sec, name)
            if value and not Path(value).is_file():
                raise ValueError(f"{path}: {name} {value!r} is not a file")
        _check_together(sec, path)
        return sec

    def check_endpoints(self, endpoints: tuple[str, ...] | list[str], *, listening: bool) -> None:
        """A ValueError where the endpoints would not carry what this file asks for."""
        if self.root_ca or self.key:
            plain = [e for e in endpoints if not e.startswith("tls/")]
            if plain:
                raise ValueError(f"the security file sets TLS, but {', '.join(plain)} is not a "
                                 "tls/ endpoint: its traffic would go in the clear (use "
                                 "tls/HOST:PORT)")
        if listening and self.user and not self.dictionary_file:
            raise ValueError("the security file sets user and password but no dictionary_file: "
                             "a listening learner checks who connects against that file, and "
                             "without it would let anyone connect")

    def zenoh_settings(self, *, listening: bool) -> tuple[tuple[str, str], ...]:
        """Zenoh config entries ``(path, json5 value)`` for this process."""
        out: list[tuple[str, str]] = []

        def put(path: str, value: object) -> None:
            out.append((path, json.dumps(value)))

        if self.user:
            put("transport/auth/usrpwd/user", self.user)
            put("transport/auth/usrpwd/password", self.password)
        if listening and self.dictionary_file:
            put("transport/auth/usrpwd/dictionary_file", self.dictionary_file)
        tls = "transport/link/tls/"
        if self.root_ca:
            put(tls + "root_ca_certificate", self.root_ca)
        if self.key and self.cert:
            side = "listen" if listening else "connect"
            put(f"{tls}{side}_private_key", self.key)
            put(f"{tls}{side}_certificate", self.cert)
        if self.mtls:
            put(tls + "enable_mtls", True)
        return tuple(out)


def _check_together(sec: Security, path: str | Path) -> None:
    """The settings that only work together are given together."""
    if bool(sec.user) != bool(sec.password):
        raise ValueError(f"{path}: user and password go together")
    if bool(sec.key) != bool(sec.cert):
        raise ValueError(f"{path}: key and cert go together")
    if sec.mtls and not (sec.root_ca and sec.key):  # else nothing would check a peer
        raise ValueError(f"{path}: mtls needs root_ca, key and cert")


def _checked(raw: dict[str, Any], path: str | Path) -> dict[str, Any]:
    """``raw`` if it names only known settings, each of its type (``"mtls": "false"`` would
    turn mutual TLS on)."""
    fields = {f.name: bool if f.name == "mtls" else str for f in dataclasses.fields(Security)}
    unknown = set(raw) - set(fields)
    if unknown:
        raise ValueError(f"{path}: unknown security settings {sorted(unknown)}; "
                         f"known: {sorted(fields)}")
    for name, value in raw.items():
        if type(value) is not fields[name]:
            kind = "true or false" if fields[name] is bool else "string"
            raise ValueError(f"{path}: {name} must be a JSON {kind}, got {json.dumps(value)}")
    return raw
