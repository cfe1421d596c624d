"""Loading the face prior's two TFLite models from the pinned ``mediapipe`` source tree.

The models (BlazeFace short range and the 468-point Face Mesh) come from the
``mediapipe`` wheel pinned in :data:`tasks.sources.core.PINS`, fetched and unpacked like
the template sources; mediapipe itself is never installed. They run on the
``ai-edge-litert`` interpreter (the TFLite runtime Google publishes on PyPI).

This is the file-access side of :mod:`tasks.faceprior.core`: the core takes the
:class:`Models` object and never touches the file system.

Integrity: :func:`tasks.sources.core.acquire` re-fetches a tree whose files have the wrong
size; here every model file is also re-hashed against the tree's ``MANIFEST.json`` (1.5 MB,
a few milliseconds) and the manifest must name the pinned wheel, so a model edited in
place (same size) is refused rather than run.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path, PurePosixPath

from anatomorph.tasks.errors import SourceError
from anatomorph.tasks.sources import core as sources

__all__ = ["Models", "DETECTOR", "LANDMARKER", "SOURCE", "load_models", "models_from_tree"]

SOURCE = "mediapipe"
DETECTOR = "mediapipe/modules/face_detection/face_detection_short_range.tflite"
LANDMARKER = "mediapipe/modules/face_landmark/face_landmark.tflite"


@dataclasses.dataclass
class Models:
    """The two interpreters, tensors allocated.

    Attributes
    ----------
    detector : ai_edge_litert.interpreter.Interpreter
        BlazeFace short range: input (1, 128, 128, 3) float32 in [-1, 1]; outputs
        regressors (1, 896, 16), classificators (1, 896, 1).
    landmarker : ai_edge_litert.interpreter.Interpreter
        Face Mesh: input (1, 192, 192, 3) float32 in [0, 1]; outputs landmarks
        (1, 1, 1, 1404) in input pixels, face presence logit (1, 1, 1, 1).
    label : str
        ``name==version`` of the source wheel.
    """

    detector: object
    landmarker: object
    label: str


def _verified(tree: Path, pin: sources.Pin, rel: str) -> Path:
    try:
        manifest = json.loads((tree / sources.MANIFEST_NAME).read_text(encoding="utf-8"))
        info = manifest["files"][rel]
        wheel_sha = manifest["source"]["wheel_sha256"]
    except (OSError, ValueError, KeyError, TypeError):
        raise SourceError(f"{pin.label}: no valid manifest entry for {rel} in {tree}") from None
    if wheel_sha != pin.sha256:
        raise SourceError(f"{pin.label}: {tree} was unpacked from another wheel; delete it "
                          "to fetch the pinned one")
    path = tree.joinpath(*PurePosixPath(rel).parts)
    if not path.is_file():
        raise SourceError(f"{pin.label}: model file missing: {path}")
    if sources.sha256_file(path) != info["sha256"]:
        raise SourceError(f"{pin.label}: model file does not match its manifest (tampered or "
                          f"corrupt): {path}; delete {tree} to fetch it again")
    return path


def _interpreter(path: Path, num_threads: int):
    try:
        from ai_edge_litert.interpreter import Interpreter, OpResolverType
    except ImportError:
        raise SourceError("the face prior needs the ai-edge-litert package "
                          "(pip install ai-edge-litert)") from None
    try:
        # the built-in kernels without the XNNPACK delegate: a few ms more per call, and
        # the runtime prints nothing to the run's stderr
        it = Interpreter(model_path=str(path), num_threads=num_threads,
                         experimental_op_resolver_type=OpResolverType.BUILTIN_WITHOUT_DEFAULT_DELEGATES)
        it.allocate_tensors()
    except (ValueError, RuntimeError) as err:
        raise SourceError(f"model file unreadable by the TFLite runtime: {path} "
                          f"({str(err).splitlines()[0] if str(err) else type(err).__name__})"
                          ) from None
    return it


def models_from_tree(tree, *, num_threads: int = 1) -> Models:
    """Verify and load the two models from an unpacked ``mediapipe`` source tree.

    ``num_threads = 1``: the models take a few milliseconds per call; one thread keeps
    the results and timings independent of the machine's load.
    """
    pin = sources.PINS[SOURCE]
    tree = Path(tree)
    det = _interpreter(_verified(tree, pin, DETECTOR), num_threads)
    lmk = _interpreter(_verified(tree, pin, LANDMARKER), num_threads)
    return Models(detector=det, landmarker=lmk, label=pin.label)


def load_models(root, *, wheel=None, num_threads: int = 1) -> Models:
    """Fetch (once) the pinned ``mediapipe`` wheel into the sources folder ``root`` and
    load its two face models (see :func:`tasks.sources.core.acquire` for ``wheel`` and the
    ``ANATOMORPH_WHEELS`` offline folder)."""
    tree = sources.acquire(SOURCE, root, wheel=wheel)
    return models_from_tree(tree, num_threads=num_threads)
