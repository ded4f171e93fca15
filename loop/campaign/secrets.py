"""Database credentials of a campaign's storage: from the environment or a file, never from a config; redaction.

The password of an RDB storage URL comes from the first of

1. the URL itself (``postgresql://user:PASSWORD@host/db``), accepted on a
   command line (``--storage``) only: a campaign config with a password in
   ``storage`` is refused (:mod:`loop.campaign.config`), because the config is
   written into ``campaign.json`` and into the study record workers read;
2. a secret file, ``--storage-secret FILE`` or the environment variable
   ``GRIPFORGE_DB_PASSWORD_FILE``: its first line is the password, and it must
   not be readable by group or others (``chmod 600 FILE``), as libpq demands
   of ``~/.pgpass``;
3. the environment variable ``GRIPFORGE_DB_PASSWORD``;
4. the driver's own sources: libpq (psycopg2) reads ``PGPASSWORD``,
   ``PGPASSFILE`` and ``~/.pgpass`` by itself.

The password reaches the driver as a connect argument (``connect_args``), so
the URL that Optuna keeps, and that errors and logs may show, has none. Every
URL that is printed or saved goes through :func:`redact` all the same.
"""

from __future__ import annotations

import os
import re
import stat
from dataclasses import dataclass, field
from pathlib import Path

from loop.errors import LoopError

__all__ = ["ENV_PASSWORD", "ENV_PASSWORD_FILE", "Credentials", "read_secret_file", "redact", "resolve_credentials",
           "url_password"]

ENV_PASSWORD = "GRIPFORGE_DB_PASSWORD"
ENV_PASSWORD_FILE = "GRIPFORGE_DB_PASSWORD_FILE"
#: ``scheme://user:password@`` in any text (a URL, an error message).
_USERINFO = re.compile(r"(?P<head>[A-Za-z][A-Za-z0-9+.\-]*://[^:/@\s]*):(?P<password>[^@\s/]*)@")
#: Dialects whose drivers take ``password`` as a connect argument (psycopg2, pymysql, mysqlclient).
_PASSWORD_ARG = ("postgresql", "postgres", "mysql", "mariadb")


def redact(text: str, *secrets: str | None) -> str:
    """``text`` with the password of every URL in it, and every given secret, replaced by ``***``."""
    out = _USERINFO.sub(lambda m: f"{m.group('head')}:***@", str(text))
    for s in secrets:
        if s:
            out = out.replace(s, "***")
    return out


def url_password(url: str) -> str | None:
    """The password written in ``url``, percent-decoded (None when it has none)."""
    from urllib.parse import unquote

    m = _USERINFO.search(url)
    return None if m is None or not m.group("password") else unquote(m.group("password"))


def read_secret_file(path: str | os.PathLike[str]) -> str:
    """The password in the first line of a secret file.

    Raises
    ------
    LoopError
        For a missing or empty file, or one readable by group or others.
    """
    p = Path(path).expanduser()
    try:
        mode = p.stat().st_mode
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise LoopError(f"--storage-secret {p}: cannot read it ({exc.strerror}); give a file holding the password"
                        ) from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise LoopError(f"--storage-secret {p}: readable by group or others (mode {stat.S_IMODE(mode):o}); "
                        f"chmod 600 {p}")
    lines = text.splitlines()
    password = lines[0].strip() if lines else ""
    if not password:
        raise LoopError(f"--storage-secret {p}: the first line is empty; put the database password there")
    return password


@dataclass(frozen=True)
class Credentials:
    """An RDB URL without its password, and where the password came from.

    Attributes
    ----------
    url : str
        The URL as the driver gets it, password removed.
    password : str or None
        None: the driver finds it itself (``PGPASSWORD``, ``~/.pgpass``), or there is none.
    source : str
        ``'url'``, ``'file'``, ``'env'``, ``'driver'``, or ``'none'`` for a dialect without passwords (for
        logs; never the password).
    """

    url: str
    password: str | None = field(repr=False)
    source: str = "driver"

    def engine_kwargs(self) -> dict:
        """SQLAlchemy ``create_engine`` keyword arguments: the password as a connect argument, pre-ping."""
        kwargs: dict = {"pool_pre_ping": True}  # a pooled connection that a server restart cut is replaced
        if self.password is not None:
            kwargs["connect_args"] = {"password": self.password}
        return kwargs

    @property
    def redacted(self) -> str:
        return redact(self.url, self.password)


def _dialect(url: str) -> str:
    return url.split(":", 1)[0].split("+", 1)[0].lower()


def resolve_credentials(url: str, secret_file: str | os.PathLike[str] | None = None) -> Credentials:
    """Split the password off ``url`` or find it (module docstring, first found wins).

    A dialect whose driver takes no password argument (SQLite) is returned as it is.

    Raises
    ------
    LoopError
        For an unreadable secret file.
    """
    if _dialect(url) not in _PASSWORD_ARG:
        return Credentials(url, None, "none")
    password = url_password(url)
    source = "url"
    if password is not None:
        url = _USERINFO.sub(lambda m: f"{m.group('head')}@", url, count=1)
    else:
        secret_file = secret_file or os.environ.get(ENV_PASSWORD_FILE) or None
        if secret_file:
            password, source = read_secret_file(secret_file), "file"
        elif os.environ.get(ENV_PASSWORD):
            password, source = os.environ[ENV_PASSWORD], "env"
        else:
            source = "driver"
    return Credentials(url, password, source)
