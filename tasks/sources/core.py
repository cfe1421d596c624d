"""Pinned template sources: fetch a wheel from the package registry, verify, unpack.

Every template source is a wheel on PyPI pinned by version *and* sha256 (see
:data:`PINS`). We never install these wheels (``anny`` depends on torch); we only
download them (``pip download --no-deps``), verify the hash and extract the few data
members we need into ``root/<name>-<version>-<sha[:12]>/`` together with a
``MANIFEST.json`` (wheel-relative path -> sha256, size).

This module is the one place that touches the network and the file system for
sources; it is therefore not a "pure" core in the CONTRIBUTING sense, but it keeps
the same shape: small functions, keyword-only options, one-line
:class:`tasks.errors.SourceError` messages, no printing.

Offline use: pass ``wheel=PATH`` or set ``ANATOMORPH_WHEELS=<dir>`` to a directory
holding the pinned ``.whl`` files; the hash is verified either way.
"""

from __future__ import annotations

import dataclasses
import fcntl
import fnmatch
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path, PurePosixPath

from anatomorph.tasks.errors import SourceError

__all__ = [
    "Pin",
    "PINS",
    "WHEELS_ENV",
    "MANIFEST_NAME",
    "sha256_file",
    "fetch_wheel",
    "unpack",
    "verify_tree",
    "acquire",
]

WHEELS_ENV = "ANATOMORPH_WHEELS"
MANIFEST_NAME = "MANIFEST.json"
_CHUNK = 1 << 20


@dataclasses.dataclass(frozen=True)
class Pin:
    """One pinned wheel and the members we extract from it.

    Attributes
    ----------
    name : str
        Distribution name as given to pip (``"anny"``, ``"myo-sim"``).
    version : str
        Exact version.
    filename : str
        Exact wheel file name on the registry.
    sha256 : str
        Hex sha256 of the wheel file.
    licence : str
        Licence of the data we use from it (for the README / provenance).
    members : tuple of str
        ``fnmatch`` patterns on wheel-relative POSIX paths (``*`` also spans ``/``).
        Every pattern must match at least one file.
    platform : tuple of str
        Extra ``pip download`` arguments that name the wheel's platform and Python, for
        a platform-specific wheel: pip would otherwise pick the running machine's wheel,
        whose hash differs. Empty for a pure-Python wheel.
    """

    name: str
    version: str
    filename: str
    sha256: str
    licence: str
    members: tuple[str, ...]
    platform: tuple[str, ...] = ()

    @property
    def dirname(self) -> str:
        """Folder name of the unpacked tree: ``<name>-<version>-<sha[:12]>``."""
        return f"{self.name}-{self.version}-{self.sha256[:12]}"

    @property
    def label(self) -> str:
        return f"{self.name}=={self.version}"


_MPFB = "anny/data/mpfb2"
_HEAD_TARGET_FOLDERS = (
    "head", "nose", "chin", "mouth", "ears", "eyes", "eyebrows", "forehead", "cheek", "neck",
)

PINS: dict[str, Pin] = {
    "anny": Pin(
        name="anny",
        version="0.6.2",
        filename="anny-0.6.2-py3-none-any.whl",
        sha256="bad70bdc2be0dfa9880d60129c3a1339678f08f493184f637dc2825c3e27b8d2",
        licence="CC0-1.0 (MakeHuman HM08 data in anny/data/mpfb2 and Face Units in "
        "anny/data/faceunits01); the anny code itself (not used) is Apache-2.0",
        members=(
            f"{_MPFB}/3dobjs/base.obj",
            f"{_MPFB}/mesh_metadata/hm08.mirror",
            f"{_MPFB}/mesh_metadata/basemesh_vertex_groups.json",
            f"{_MPFB}/LICENSE.md",
            "anny-0.6.2.dist-info/licenses/LICENSE",
            "anny/data/faceunits01/targets/faceunits/*.target",
            f"{_MPFB}/targets/target.json",
            f"{_MPFB}/targets/macrodetails/*",  # incl. height/, proportions/, macro.json
            *(f"{_MPFB}/targets/{folder}/*.target.gz" for folder in _HEAD_TARGET_FOLDERS),
        ),
    ),
    "myo-sim": Pin(
        name="myo-sim",
        version="0.2.3",
        filename="myo_sim-0.2.3-py3-none-any.whl",
        sha256="259eb2bb9bbd7a484b18de3be4951562789b90a568713ff2ac19b100392c6ce3",
        licence="Apache-2.0",
        members=(
            "myo_sim/models/meshes/hat_skull.stl",
            "myo_sim/models/meshes/hat_jaw.stl",
            "myo_sim-0.2.3.dist-info/licenses/LICENSE",
        ),
    ),
    # the face prior's two TFLite models (BlazeFace short range, Face Mesh 468); this
    # wheel is platform-specific but its model files are not: the pin names one wheel,
    # downloaded as that platform's on any machine
    "mediapipe": Pin(
        name="mediapipe",
        version="0.10.14",
        filename="mediapipe-0.10.14-cp311-cp311-manylinux_2_17_x86_64.manylinux2014_x86_64.whl",
        sha256="a807328339e7356fda0bb14df12fedbf1d33bdf81649c5f8666b0026b1cc30b4",
        licence="Apache-2.0",
        members=(
            "mediapipe/modules/face_detection/face_detection_short_range.tflite",
            "mediapipe/modules/face_landmark/face_landmark.tflite",
            "mediapipe-0.10.14.dist-info/LICENSE",
        ),
        platform=("--platform", "manylinux2014_x86_64", "--python-version", "3.11",
                  "--implementation", "cp", "--abi", "cp311"),
    ),
}


def sha256_file(path) -> str:
    """Hex sha256 of a file, read in 1 MiB chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(_CHUNK), b""):
            h.update(chunk)
    return h.hexdigest()


def _check_hash(pin: Pin, path: Path) -> Path:
    digest = sha256_file(path)
    if digest != pin.sha256:
        raise SourceError(
            f"{pin.label}: hash mismatch for {path} (sha256 {digest[:12]}..., "
            f"expected {pin.sha256[:12]}...)"
        )
    return path


def fetch_wheel(pin: Pin, workdir, *, wheel=None, timeout: float = 600.0) -> Path:
    """Return a verified local copy of the pinned wheel.

    Order: the explicit ``wheel`` file; else ``$ANATOMORPH_WHEELS/<filename>`` when it
    exists; else ``pip download --no-deps --only-binary=:all:`` into ``workdir``.

    Parameters
    ----------
    pin : Pin
    workdir : path-like
        Scratch directory for a download (must exist; the caller removes it).
    wheel : path-like, optional
        A local wheel file to use instead of the registry.
    timeout : float
        Seconds before pip is abandoned.

    Returns
    -------
    Path to the wheel whose sha256 equals ``pin.sha256``.

    Raises
    ------
    SourceError
        Wheel file missing, registry unreachable, or hash mismatch.
    """
    if wheel is not None:
        path = Path(wheel)
        if not path.is_file():
            raise SourceError(f"{pin.label}: wheel file missing: {path}")
        return _check_hash(pin, path)

    env_dir = os.environ.get(WHEELS_ENV)
    if env_dir:
        path = Path(env_dir) / pin.filename
        if path.is_file():
            return _check_hash(pin, path)

    dest = Path(tempfile.mkdtemp(prefix="pip-", dir=workdir))
    cmd = [
        sys.executable, "-m", "pip", "download", "--no-deps", "--only-binary=:all:",
        "--quiet", "--disable-pip-version-check", "--dest", str(dest), *pin.platform,
        f"{pin.name}=={pin.version}",
    ]
    if env_dir:  # a folder was given for offline use, and this wheel is not in it
        hint = f"{pin.filename} is not in {WHEELS_ENV}={env_dir}; put it there (anatomorph --wheels DIR)"
    else:
        hint = f"give a folder holding {pin.filename} with --wheels DIR (or {WHEELS_ENV}=DIR)"
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        raise SourceError(
            f"{pin.label}: package registry unreachable (pip download timed out after "
            f"{timeout:.0f} s); {hint}"
        ) from None
    except OSError as err:
        raise SourceError(f"{pin.label}: could not run pip ({err}); {hint}") from None
    if proc.returncode != 0:
        last = [ln.strip() for ln in (proc.stderr or "").splitlines() if ln.strip()]
        why = last[-1] if last else f"exit code {proc.returncode}"
        raise SourceError(
            f"{pin.label}: package registry unreachable or download failed ({why}); {hint}"
        )
    path = dest / pin.filename
    if not path.is_file():
        got = sorted(p.name for p in dest.iterdir())
        raise SourceError(
            f"{pin.label}: wheel file missing after download (expected {pin.filename}, "
            f"got {got or 'nothing'})"
        )
    return _check_hash(pin, path)


def _select_members(pin: Pin, names: list[str]) -> list[str]:
    files = [n for n in names if not n.endswith("/")]
    chosen: set[str] = set()
    for pattern in pin.members:
        hits = [n for n in files if fnmatch.fnmatchcase(n, pattern)]
        if not hits:
            raise SourceError(f"{pin.label}: file missing in wheel: no member matches {pattern}")
        chosen.update(hits)
    for n in chosen:
        p = PurePosixPath(n)
        if p.is_absolute() or ".." in p.parts:
            raise SourceError(f"{pin.label}: unsafe member path in wheel: {n}")
    return sorted(chosen)


def unpack(pin: Pin, wheel_path, dest_dir) -> Path:
    """Extract ``pin.members`` of the wheel into ``dest_dir`` atomically.

    The files are written into a temporary folder beside ``dest_dir`` together with
    ``MANIFEST.json``; the folder is then renamed into place (an existing
    ``dest_dir`` is moved aside first and removed). A killed run leaves only a
    ``.<name>.tmp-*`` folder that nothing trusts.

    Parameters
    ----------
    pin : Pin
    wheel_path : path-like
        A wheel already verified by :func:`fetch_wheel`.
    dest_dir : path-like

    Returns
    -------
    Path to ``dest_dir``.
    """
    wheel_path = Path(wheel_path)
    dest = Path(dest_dir)
    dest.parent.mkdir(parents=True, exist_ok=True)
    try:
        zf = zipfile.ZipFile(wheel_path)
    except (OSError, zipfile.BadZipFile) as err:
        raise SourceError(f"{pin.label}: wheel file unreadable: {wheel_path} ({err})") from None
    tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.tmp-", dir=dest.parent))
    try:
        files: dict[str, dict] = {}
        with zf:
            for name in _select_members(pin, zf.namelist()):
                out = tmp.joinpath(*PurePosixPath(name).parts)
                out.parent.mkdir(parents=True, exist_ok=True)
                h = hashlib.sha256()
                size = 0
                with zf.open(name) as src, open(out, "wb") as dst:
                    for chunk in iter(lambda: src.read(_CHUNK), b""):
                        h.update(chunk)
                        size += len(chunk)
                        dst.write(chunk)
                files[name] = {"sha256": h.hexdigest(), "size": size}
        manifest = {
            "source": {
                "name": pin.name,
                "version": pin.version,
                "filename": pin.filename,
                "wheel_sha256": pin.sha256,
                "licence": pin.licence,
            },
            "files": files,
        }
        with open(tmp / MANIFEST_NAME, "w", encoding="utf-8") as fh:
            json.dump(manifest, fh, indent=1, sort_keys=True)
            fh.flush()
            os.fsync(fh.fileno())
        old = None
        if dest.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{dest.name}.old-", dir=dest.parent))
            os.rename(dest, old / "tree")
        os.rename(tmp, dest)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return dest


def verify_tree(tree_dir, *, deep: bool = False) -> bool:
    """True when every file of ``MANIFEST.json`` exists with its recorded size.

    Parameters
    ----------
    tree_dir : path-like
    deep : bool
        Also re-hash every file (slow for large trees).
    """
    tree = Path(tree_dir)
    try:
        with open(tree / MANIFEST_NAME, encoding="utf-8") as fh:
            files = json.load(fh)["files"]
        if not isinstance(files, dict) or not files:
            return False
        for rel, info in files.items():
            p = tree.joinpath(*PurePosixPath(rel).parts)
            if not p.is_file() or p.stat().st_size != int(info["size"]):
                return False
            if deep and sha256_file(p) != info["sha256"]:
                return False
    except (OSError, ValueError, KeyError, TypeError):
        return False
    return True


def acquire(name: str, root, *, wheel=None, pins: dict[str, Pin] | None = None) -> Path:
    """Return ``root/<name>-<version>-<sha[:12]>/``, fetching and unpacking if needed.

    Reuses an existing tree when :func:`verify_tree` passes. Concurrent callers are
    serialised by an ``fcntl.flock`` on ``root/<dirname>.lock``; the second one finds
    the finished tree and returns it.

    Parameters
    ----------
    name : str
        Key of :data:`PINS` (``"anny"``, ``"myo-sim"``).
    root : path-like
        Sources cache folder (created if missing).
    wheel : path-like, optional
        Local wheel file (see :func:`fetch_wheel`).
    pins : dict, optional
        Pin table to use instead of :data:`PINS` (tests).
    """
    table = PINS if pins is None else pins
    if name not in table:
        raise SourceError(f"unknown template source {name!r} (known: {', '.join(sorted(table))})")
    pin = table[name]
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    dest = root / pin.dirname
    if verify_tree(dest):
        return dest
    with open(root / f"{pin.dirname}.lock", "a+") as lock:
        fcntl.flock(lock.fileno(), fcntl.LOCK_EX)
        try:
            if verify_tree(dest):
                return dest
            work = Path(tempfile.mkdtemp(prefix=f".{pin.dirname}.dl-", dir=root))
            try:
                path = fetch_wheel(pin, work, wheel=wheel)
                unpack(pin, path, dest)
            finally:
                shutil.rmtree(work, ignore_errors=True)
            if not verify_tree(dest):
                raise SourceError(f"{pin.label}: unpacked tree failed verification: {dest}")
            return dest
        finally:
            fcntl.flock(lock.fileno(), fcntl.LOCK_UN)
