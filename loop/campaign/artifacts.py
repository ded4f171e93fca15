"""Run folders and surrogate versions moved between machines through Optuna's artifact store.

Stores (:func:`open_artifact_store`):

* a folder path (``/mnt/gripforge/artifacts``): ``optuna.artifacts.FileSystemArtifactStore``,
  for a filesystem every machine mounts (NFS, CephFS, ...);
* ``s3://BUCKET``: ``optuna.artifacts.Boto3ArtifactStore`` for S3 and S3-compatible services (MinIO, Ceph RGW);
  only when ``boto3`` is installed (it is not a dependency); the endpoint and keys come from boto3's own
  configuration (``AWS_ENDPOINT_URL``, ``AWS_ACCESS_KEY_ID``, ``~/.aws/credentials``, ...).

Both are wrapped in ``optuna.artifacts.Backoff`` (retries of the store's calls).

A folder travels as one ``.tar.gz`` (its ``.lock`` and checkpoint left out)
uploaded with ``optuna.artifacts.upload_artifact`` on the trial (or the
campaign's record study); the user attribute ``artifact`` keeps its id, its
SHA-256, its size and its file count. :func:`fetch_folder` downloads it,
checks the SHA-256, unpacks it into a temporary folder (members with absolute
paths, ``..`` or links are refused) and moves the files in under the run
folder's lock, ``result.json`` last, so a folder with ``result.json`` is
always complete.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import tarfile
import tempfile
import uuid
from pathlib import Path
from typing import Any

from loop.errors import LoopError

__all__ = ["fetch_folder", "open_artifact_store", "pack_folder", "upload_folder"]

#: Files a packed run folder leaves out.
SKIP = {".lock", "checkpoint.npz"}


def open_artifact_store(spec: str) -> Any:
    """The artifact store of ``spec`` (a folder path, or ``s3://BUCKET``; module docstring)."""
    from optuna.artifacts import Backoff, FileSystemArtifactStore

    if spec.startswith("s3://"):
        bucket = spec[len("s3://"):].strip("/")
        if not bucket or "/" in bucket:
            raise LoopError(f"--artifacts {spec}: give s3://BUCKET (no key prefix)")
        try:
            import boto3  # noqa: F401
        except ImportError:
            raise LoopError(f"--artifacts {spec} needs the package boto3 (pip install boto3); or give a folder on a "
                            "filesystem every machine mounts") from None
        from optuna.artifacts import Boto3ArtifactStore

        return Backoff(Boto3ArtifactStore(bucket))
    if "://" in spec:
        raise LoopError(f"--artifacts {spec}: give a folder path or s3://BUCKET")
    path = Path(spec).expanduser().resolve()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise LoopError(f"--artifacts {path}: cannot create it ({exc.strerror})") from None
    return Backoff(FileSystemArtifactStore(str(path)))


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def pack_folder(folder: Path, dest: Path) -> int:
    """Write ``folder``'s files (not :data:`SKIP`) into the gzip tar ``dest``; returns the file count."""
    files = sorted(p for p in Path(folder).rglob("*") if p.is_file() and not p.is_symlink() and p.name not in SKIP)
    with tarfile.open(dest, "w:gz") as tar:
        for p in files:
            tar.add(p, arcname=str(p.relative_to(folder)), recursive=False)
    return len(files)


def upload_folder(store: Any, folder: str | Path, study_or_trial: Any) -> dict:
    """Pack ``folder`` and upload it as an artifact of a trial or study; returns the ``artifact`` record."""
    from optuna.artifacts import upload_artifact

    folder = Path(folder)
    with tempfile.TemporaryDirectory(prefix="gripforge-up-") as tmp:
        path = Path(tmp) / f"{folder.name}.tar.gz"
        n = pack_folder(folder, path)
        artifact_id = upload_artifact(artifact_store=store, file_path=str(path), study_or_trial=study_or_trial,
                                      mimetype="application/gzip", encoding=None)
        return {"id": artifact_id, "sha256": _sha256(path), "bytes": path.stat().st_size, "files": n,
                "name": folder.name}


def _safe_members(tar: tarfile.TarFile, where: str) -> list[tarfile.TarInfo]:
    members = tar.getmembers()
    for m in members:
        parts = Path(m.name).parts
        if m.name.startswith("/") or ".." in parts or not (m.isfile() or m.isdir()):
            raise LoopError(f"artifact {where}: member {m.name!r} is not a plain relative file; refusing to unpack it")
    return members


def fetch_folder(store: Any, artifact: dict, dest: str | Path, marker: str = "result.json") -> bool:
    """Download an uploaded folder into ``dest`` unless ``dest/marker`` is there; True when it downloaded.

    Raises
    ------
    LoopError
        For an artifact that is missing from the store, or whose SHA-256 differs from its record.
    """
    from optuna.artifacts import download_artifact
    from optuna.artifacts.exceptions import ArtifactNotFound

    from loop.campaign.evaluate import folder_lock

    dest = Path(dest)
    if (dest / marker).is_file():
        return False
    dest.parent.mkdir(parents=True, exist_ok=True)
    with folder_lock(dest):
        if (dest / marker).is_file():
            return False
        tmp = dest.parent / f".fetch-{dest.name}-{uuid.uuid4().hex[:8]}"
        tmp.mkdir()
        try:
            archive = tmp / "folder.tar.gz"
            try:
                download_artifact(artifact_store=store, file_path=str(archive), artifact_id=artifact["id"])
            except ArtifactNotFound:
                raise LoopError(f"artifact {artifact['id']} of {dest.name} is not in the artifact store; is "
                                "--artifacts the store the workers upload to?") from None
            if _sha256(archive) != artifact.get("sha256"):
                raise LoopError(f"artifact {artifact['id']} of {dest.name}: SHA-256 differs from the trial's record")
            unpacked = tmp / "folder"
            with tarfile.open(archive, "r:gz") as tar:
                members = _safe_members(tar, artifact["id"])
                try:
                    tar.extractall(unpacked, members=members, filter="data")
                except TypeError:  # Python < 3.11.4: no filter argument (the members were checked above)
                    tar.extractall(unpacked, members=members)  # noqa: S202
            files = sorted((p for p in unpacked.rglob("*") if p.is_file()), key=lambda p: p.name == marker)
            for p in files:
                target = dest / p.relative_to(unpacked)
                target.parent.mkdir(parents=True, exist_ok=True)
                os.replace(p, target)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    return True
