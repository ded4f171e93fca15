"""Database credentials of a campaign's storage: from a file or the environment, never from a URL; redaction.

A storage URL never carries a password, in any form: neither as user info
(``postgresql://user:PASSWORD@host/db``) nor as a query parameter
(``?password=...``, ``?sslpassword=...``, any case; see :func:`url_secrets`).
Such a URL is refused (:func:`check_url`) wherever one is given: a campaign
config's ``storage`` (written into ``campaign.json``, the report and the study
record workers read), ``campaign worker --storage`` (visible to every user
in ``ps``) and ``GRIPFORGE_STORAGE``. The password comes from the first of

1. a secret file, ``--storage-secret FILE`` or the environment variable
   ``GRIPFORGE_DB_PASSWORD_FILE``: its first line is the password, and it must
   not be readable by group or others (``chmod 600 FILE``), as libpq demands
   of ``~/.pgpass``;
2. the environment variable ``GRIPFORGE_DB_PASSWORD``;
3. the driver's own sources: libpq (psycopg2) reads ``PGPASSWORD``,
   ``PGPASSFILE`` and ``~/.pgpass`` by itself.

The password reaches the driver as a connect argument (``connect_args``), so
the URL that Optuna keeps, and that errors and logs may show, has none. Every
URL or message that is printed or saved goes through :func:`redact` all the
same (user info and secret query parameters become ``***``).
"""

from __future__ import annotations

import os
import re
import stat
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import unquote, unquote_plus

from loop.errors import LoopError

__all__ = ["ENV_PASSWORD", "ENV_PASSWORD_FILE", "SECRET_HINT", "Credentials", "check_url", "read_secret_file",
           "redact", "resolve_credentials", "url_password", "url_secrets"]

ENV_PASSWORD = "GRIPFORGE_DB_PASSWORD"
ENV_PASSWORD_FILE = "GRIPFORGE_DB_PASSWORD_FILE"
#: Where a password goes instead of the URL (the end of every refusal).
SECRET_HINT = ("give the password by --storage-secret FILE (first line, chmod 600), GRIPFORGE_DB_PASSWORD_FILE, "
               "GRIPFORGE_DB_PASSWORD, PGPASSWORD or ~/.pgpass")
#: ``scheme://user:password@`` in any text (a URL, an error message). The password runs to the last ``@``
#: before white space or a quote (it may hold ``/``, ``:`` or ``@``: better too much hidden than too little).
_USERINFO = re.compile(r"(?P<head>[A-Za-z][A-Za-z0-9+.\-]*://[^:/@\s'\"]*):(?P<password>[^\s'\"]*)@")
#: ``?key=value`` / ``&key=value`` / ``;key=value`` in any text; the key is checked by :func:`_secret_key`.
_PARAM = re.compile(r"(?P<sep>[?&;])(?P<key>[^=&;#?\s'\"]+)=(?P<value>[^&;#\s'\"]*)")
#: Parts of a query key that name a secret (``password``, ``sslpassword``, ``passwd``, ``pwd``, ``token``, ...).
_SECRET_PARTS = ("pass", "pwd", "secret", "token", "apikey", "api_key", "api-key", "credential", "private_key")
#: Keys that contain such a part but hold no secret: ``passfile`` names a file (the way libpq reads one).
_NOT_SECRET = ("passfile",)
#: Dialects whose drivers take ``password`` as a connect argument (psycopg2, pymysql, mysqlclient).
_PASSWORD_ARG = ("postgresql", "postgres", "mysql", "mariadb")


def _secret_key(key: str) -> bool:
    k = unquote_plus(key).strip().lower()
    return k not in _NOT_SECRET and any(p in k for p in _SECRET_PARTS)


def redact(text: str, *secrets: str | None) -> str:
    """``text`` with the password of every URL in it, every secret query parameter and every given secret
    replaced by ``***``."""
    out = _USERINFO.sub(lambda m: f"{m.group('head')}:***@", str(text))
    out = _PARAM.sub(lambda m: f"{m.group('sep')}{m.group('key')}=***" if _secret_key(m.group("key"))
                     else m.group(0), out)
    for s in secrets:
        if s:
            out = out.replace(s, "***")
    return out


def url_secrets(url: str) -> list[tuple[str, str]]:
    """The secrets written in ``url``: ``(where, value)`` pairs, ``where`` being ``'user info'`` or
    ``"query parameter 'KEY'"`` (values percent-decoded; empty values are no secret)."""
    found: list[tuple[str, str]] = []
    head, sep, rest = str(url).partition("://")
    if not sep:
        return found
    # user:password@ as SQLAlchemy parses it (a user without ':' or '/', the password up to an '@'), taken to
    # the last '@' so that a password holding one is found whole
    m = re.match(r"[^:/]*:(?P<password>.*)$", rest.rsplit("@", 1)[0], re.S) if "@" in rest else None
    if m is not None and m.group("password"):
        found.append(("user info", unquote(m.group("password"))))
    query = rest.split("?", 1)[1] if "?" in rest else ""
    for part in re.split(r"[&;]", query.split("#", 1)[0]):
        key, eq, value = part.partition("=")
        if eq and value and _secret_key(key):
            found.append((f"query parameter {unquote_plus(key)!r}", unquote_plus(value)))
    return found


def url_password(url: str) -> str | None:
    """The first secret written in ``url`` (user info or a query parameter), None when it has none."""
    found = url_secrets(url)
    return found[0][1] if found else None


def check_url(url: str, what: str = "storage") -> str:
    """``url`` when it carries no password; else a :class:`~loop.errors.LoopError` naming ``what`` and the fix.

    Parameters
    ----------
    url : str
    what : str
        The field or option the URL came from (``storage``, ``--storage``, ``GRIPFORGE_STORAGE``), named
        in the message.
    """
    found = url_secrets(url)
    if found:
        where = " and ".join(w for w, _ in found)
        secrets = [v for _, v in found]
        raise LoopError(f"{what} = {redact(url, *secrets)!r} holds a password ({where}); a URL is written to "
                        f"campaign.json, reports, the study record and shows in ps: drop it from the URL and "
                        f"{SECRET_HINT}")
    return url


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
    except (OSError, UnicodeDecodeError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) else "not UTF-8 text"
        raise LoopError(f"--storage-secret {p}: cannot read it ({reason}); give a file holding the password"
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
    """An RDB URL (which holds no password) and the password found for it elsewhere.

    Attributes
    ----------
    url : str
        The URL as the driver gets it.
    password : str or None
        None: the driver finds it itself (``PGPASSWORD``, ``~/.pgpass``), or there is none.
    source : str
        ``'file'``, ``'env'``, ``'driver'``, or ``'none'`` for a dialect without passwords (for logs; never the
        password).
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


def url_dialect(url: str) -> str:
    """The database kind of a storage URL: ``postgresql+psycopg2://...`` -> ``postgresql``."""
    return url.split(":", 1)[0].split("+", 1)[0].lower()


def resolve_credentials(url: str, secret_file: str | os.PathLike[str] | None = None,
                        what: str = "storage") -> Credentials:
    """Find the password of ``url`` (module docstring, first found wins).

    A dialect whose driver takes no password argument (SQLite) is returned as it is.

    Raises
    ------
    LoopError
        For a URL that carries a password (:func:`check_url`, naming ``what``), or an unreadable secret file.
    """
    check_url(url, what)
    if url_dialect(url) not in _PASSWORD_ARG:
        return Credentials(url, None, "none")
    secret_file = secret_file or os.environ.get(ENV_PASSWORD_FILE) or None
    if secret_file:
        return Credentials(url, read_secret_file(secret_file), "file")
    if os.environ.get(ENV_PASSWORD):
        return Credentials(url, os.environ[ENV_PASSWORD], "env")
    return Credentials(url, None, "driver")
