"""What a recording needs to be explained later: package versions, git revision, file checksums.

The caller passes the result as `Recorder(metadata=...)`, and files (DBC, EDS, scenario)
as attachments built with `attachment_from_file`.
"""

from __future__ import annotations

import hashlib
import os
import platform
import subprocess
import sys
from collections.abc import Iterable
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

DEFAULT_PACKAGES = ("hil-iftc", "numpy", "pin", "fmpy", "mcap", "python-can", "eclipse-zenoh",
                    "canopen", "cantools")

_MEDIA_TYPES = {".dbc": "text/x-dbc", ".eds": "text/x-eds", ".toml": "application/toml",
                ".json": "application/json", ".urdf": "application/xml", ".xml": "application/xml",
                ".fmu": "application/zip", ".txt": "text/plain"}


def package_versions(packages: Iterable[str] = DEFAULT_PACKAGES) -> dict[str, str]:
    out = {"python": platform.python_version()}
    for p in packages:
        try:
            out[p] = version(p)
        except PackageNotFoundError:
            out[p] = "not installed"
    return out


def git_info(repo_dir: str | os.PathLike[str] | None = None) -> dict[str, str]:
    """Revision and dirty flag of the checkout; 'unknown' outside a git checkout."""
    cwd = Path(repo_dir) if repo_dir is not None else Path(__file__).resolve().parents[2]
    def git(*args: str) -> str:
        try:
            r = subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, timeout=5)
        except (OSError, subprocess.SubprocessError):
            return ""
        return r.stdout.strip() if r.returncode == 0 else ""
    rev = git("rev-parse", "HEAD")
    return {"revision": rev or "unknown",
            "dirty": ("yes" if git("status", "--porcelain") else "no") if rev else "unknown"}


def file_sha256(path: str | os.PathLike[str]) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def collect_provenance(packages: Iterable[str] = DEFAULT_PACKAGES,
                       repo_dir: str | os.PathLike[str] | None = None,
                       fmu_path: str | os.PathLike[str] | None = None) -> dict[str, dict[str, str]]:
    """Metadata records for a recording: {"versions": ..., "git": ..., "host": ..., "fmu": ...}."""
    md: dict[str, dict[str, str]] = {
        "versions": package_versions(packages),
        "git": git_info(repo_dir),
        "host": {"node": platform.node(), "platform": platform.platform(),
                 "cpus": str(os.cpu_count()), "argv": " ".join(sys.argv)},
    }
    if fmu_path is not None:
        md["fmu"] = {"path": os.fspath(fmu_path), "sha256": file_sha256(fmu_path)}
    return md


def attachment_from_file(path: str | os.PathLike[str], media_type: str | None = None) -> tuple[str, str, bytes]:
    p = Path(path)
    return (p.name, media_type or _MEDIA_TYPES.get(p.suffix.lower(), "application/octet-stream"),
            p.read_bytes())
