"""MediaPipe's face mesh, a real trained landmark detector, run beside diffhead in a child process,
with MediaPipe's selfie segmentation in the same child (``segment.kind = "selfie"``).

MediaPipe 0.10.14's wheel ships the face detector and the face-landmark model
(``face_detection_short_range.tflite``, ``face_landmark.tflite``) with the graphs that run them;
the legacy ``mediapipe.solutions.face_mesh.FaceMesh`` runs them on the CPU with no download (and
``selfie_segmentation.SelfieSegmentation`` the wheel's ``selfie_segmentation.tflite``). It
needs numpy 2, and bpy 5.0.1 needs numpy < 2, so it lives in a virtual environment of its own:

- ``diffhead landmarks --install-detector`` makes it (``python -m venv`` and ``pip install
  mediapipe==0.10.14``) in ``~/.cache/diffhead/detector``;
- :class:`FaceMeshDetector` starts that environment's Python on ``detector_worker.py`` and sends
  it images through a pipe (the protocol is in that file's docstring), one model load per detector;
- ``$DIFFHEAD_DETECTOR_PYTHON`` names another Python that has mediapipe, instead of the cache's.

Landmarks come back in diffhead's pixel convention (column, row; pixel centres at integers, as the
rasteriser's :func:`~optimizer.render.rasterize.project`): MediaPipe puts the image's edges at 0
and 1, so ``x_pixel = x * width - 0.5``.
"""

from __future__ import annotations

import os
import select
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

__all__ = [
    "PINNED_MEDIAPIPE",
    "DetectorError",
    "FaceMeshDetector",
    "default_detector_dir",
    "detector_python",
    "install_detector",
    "NUM_MESH_LANDMARKS",
]

#: the MediaPipe release whose wheel carries the models (later wheels dropped the legacy solutions)
PINNED_MEDIAPIPE = "0.10.14"
#: the face mesh's own points (468-477 are the refined iris points)
NUM_MESH_LANDMARKS = 468
#: the landmark counts a reply may carry (0: no face): the mesh alone, or with the iris points
REPLY_COUNTS = (0, NUM_MESH_LANDMARKS, NUM_MESH_LANDMARKS + 10)
#: seconds the child may take to load its model, and to answer one image (about 30 ms at 512 px
#: on a CPU; the bounds leave room for a busy machine)
START_SECONDS = 120.0
IMAGE_SECONDS = 60.0
#: images must be smaller than this a side (a request's size is bounded before it is sent)
MAX_SIDE = 8192
WORKER = Path(__file__).resolve().with_name("detector_worker.py")
INSTALL_HINT = "run `diffhead landmarks --install-detector` once"


class DetectorError(ValueError):
    """The landmark detector is missing or failed; the message says what to do."""


def default_detector_dir() -> Path:
    return Path.home() / ".cache" / "diffhead" / "detector"


def _venv_python(folder: Path) -> Path:
    return folder / ("Scripts/python.exe" if os.name == "nt" else "bin/python")


def detector_python(python: str | os.PathLike | None = None) -> Path:
    """The Python that runs the detector: ``python``, else ``$DIFFHEAD_DETECTOR_PYTHON``, else the
    cache's environment (:func:`default_detector_dir`); :class:`DetectorError` naming the command
    to run when it is not there."""
    chosen = python or os.environ.get("DIFFHEAD_DETECTOR_PYTHON")
    path = Path(chosen).expanduser() if chosen else _venv_python(default_detector_dir())
    if not path.is_file():
        where = (
            f"{'the given' if python else '$DIFFHEAD_DETECTOR_PYTHON'} {path}"
            if chosen
            else str(path)
        )
        raise DetectorError(
            f"the landmark detector (MediaPipe {PINNED_MEDIAPIPE}'s face mesh) is not installed: "
            f"no Python at {where}; {INSTALL_HINT} (it makes a virtual environment in "
            f"{default_detector_dir()})"
        )
    return path


def install_detector(
    folder: str | os.PathLike | None = None, base_python: str = sys.executable, report=print
) -> Path:
    """Make the detector's environment in ``folder`` (default :func:`default_detector_dir`):
    a virtual environment with ``mediapipe==PINNED_MEDIAPIPE``; checked by starting the detector.
    Returns its Python. An existing environment is reused (pip makes it match the pin)."""
    folder = Path(folder) if folder is not None else default_detector_dir()
    python = _venv_python(folder)
    if not python.is_file():
        report(f"diffhead landmarks: making a virtual environment in {folder}")
        done = subprocess.run(
            [base_python, "-m", "venv", str(folder)], capture_output=True, text=True
        )
        if done.returncode:
            raise DetectorError(
                f"python -m venv {folder} failed (exit {done.returncode}): "
                f"{(done.stderr or done.stdout).strip()[-600:]}"
            )
    report(
        f"diffhead landmarks: pip install mediapipe=={PINNED_MEDIAPIPE} (with numpy 2 and OpenCV, in that "
        "environment only)"
    )
    done = subprocess.run(
        [
            str(python),
            "-m",
            "pip",
            "install",
            "--disable-pip-version-check",
            "-q",
            f"mediapipe=={PINNED_MEDIAPIPE}",
        ],
        capture_output=True,
        text=True,
    )
    if done.returncode:
        raise DetectorError(
            f"pip install mediapipe=={PINNED_MEDIAPIPE} into {folder} failed (exit "
            f"{done.returncode}): {(done.stderr or done.stdout).strip()[-800:]}"
        )
    with FaceMeshDetector(python):  # the model loads: the environment works
        pass
    return python


class FaceMeshDetector:
    """``detect(rgb uint8 (H, W, 3)) -> (478, 2) pixel positions, or None where no face is found``.

    One child process per detector (the model loads once); use it as a context manager, or call
    :meth:`close`. Images are sent whole through a pipe, so a call costs the detection (about
    30 ms at 512 px) and a copy."""

    def __init__(
        self,
        python: str | os.PathLike | None = None,
        start_seconds: float = START_SECONDS,
        image_seconds: float = IMAGE_SECONDS,
    ) -> None:
        self.python = detector_python(python)
        self.image_seconds = image_seconds
        self._log = tempfile.TemporaryFile()
        env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
        env.update(
            {"GLOG_minloglevel": "2", "TF_CPP_MIN_LOG_LEVEL": "2", "PYTHONWARNINGS": "ignore"}
        )
        self._process = subprocess.Popen(
            [str(self.python), str(WORKER)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self._log,
            env=env,
            bufsize=0,  # unbuffered: every read and write is bounded by select's deadline
        )
        try:
            ready = self._read(4, start_seconds, "to load its model")
        except DetectorError as exc:
            self.close()
            raise DetectorError(f"{exc}; {INSTALL_HINT}") from None
        if ready != b"DHFM":
            tail = self._tail()
            self.close()
            raise DetectorError(
                f"the landmark detector did not start with {self.python} (it answered "
                f"{ready!r}, not the protocol's greeting): {tail}; {INSTALL_HINT}"
            )

    def _tail(self) -> str:
        if self._log.closed:
            return "no output"
        self._log.seek(0)
        lines = [
            line
            for line in self._log.read().decode(errors="replace").splitlines()
            if line.strip() and not line.startswith(("W0000", "I0000", "WARNING: All log"))
        ]
        return " / ".join(lines[-6:]) or "no output"

    def _stopped(self, why: str, ended: bool = False) -> DetectorError:
        """Stop the child (it is not answering as the protocol says) and name it; ``ended``:
        its output ended, so it is exiting by itself (given a moment for its exit code)."""
        try:
            code = self._process.wait(timeout=5 if ended else 0)
        except subprocess.TimeoutExpired:
            self._process.kill()
            code = self._process.wait()
        return DetectorError(
            f"the landmark detector {self.python} {why} (exit {code}): {self._tail()}"
        )

    def _ready(self, stream, writing: bool, deadline: float, what: str) -> None:
        if os.name == "nt":  # pragma: no cover - select() takes no pipes there: blocking I/O
            return
        remaining = deadline - time.monotonic()
        fds = ([], [stream], []) if writing else ([stream], [], [])
        if remaining <= 0 or not any(select.select(*fds, remaining)):
            raise self._stopped(f"gave no answer in {deadline - self._started:.0f} s {what}")

    def _read(self, size: int, seconds: float, what: str) -> bytes:
        self._started = time.monotonic()
        deadline = self._started + seconds
        data = b""
        while len(data) < size:
            self._ready(self._process.stdout, False, deadline, what)
            chunk = self._process.stdout.read(size - len(data))
            if not chunk:
                raise self._stopped(f"ended while waiting {what}", ended=True)
            data += chunk
        return data

    def _write(self, data: bytes, seconds: float) -> None:
        self._started = time.monotonic()
        deadline = self._started + seconds
        view = memoryview(data)
        while view:
            self._ready(self._process.stdin, True, deadline, "to take an image")
            try:
                written = self._process.stdin.write(view[: 1 << 16])
            except (BrokenPipeError, OSError):
                raise self._stopped("ended before taking an image", ended=True) from None
            view = view[written or 0 :]

    def _send(self, image: np.ndarray, task: int) -> None:
        """One request of the protocol (``detector_worker.py``) for a checked image."""
        if self._process.poll() is not None:
            raise DetectorError(
                f"the landmark detector has stopped (exit {self._process.returncode})"
            )
        height, width = image.shape[:2]
        self._write(
            struct.pack("<III", height, width, task) + np.ascontiguousarray(image).tobytes(),
            self.image_seconds,
        )

    @staticmethod
    def _checked(image: np.ndarray) -> np.ndarray:
        image = np.asarray(image)
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(
                f"the landmark detector takes RGB uint8 (H, W, 3) images, got {image.dtype} "
                f"{image.shape}"
            )
        if not (0 < image.shape[0] < MAX_SIDE and 0 < image.shape[1] < MAX_SIDE):
            raise ValueError(
                f"the landmark detector takes images of 1 to {MAX_SIDE - 1} pixels a side, got "
                f"{image.shape[1]} x {image.shape[0]}"
            )
        return image

    def person(self, image: np.ndarray) -> np.ndarray:
        """MediaPipe's selfie segmentation of ``image`` (RGB uint8 ``(H, W, 3)``): ``(H, W)``
        float32, each pixel's probability of being the person (in steps of 1/255)."""
        image = self._checked(image)
        self._send(image, task=1)
        height, width = image.shape[:2]
        what = f"for the selfie segmentation of a {width} x {height} image"
        (count,) = struct.unpack("<I", self._read(4, self.image_seconds, what))
        if count != height * width:  # checked before reading: the count sizes the read
            raise self._stopped(f"answered {count} mask values {what}, not {height * width}")
        found = np.frombuffer(self._read(count, self.image_seconds, what), np.uint8)
        return found.reshape(height, width).astype(np.float32) / 255.0

    def normalised(self, image: np.ndarray) -> np.ndarray | None:
        """MediaPipe's own ``(478, 3)`` normalised landmarks for ``image``, or None."""
        image = self._checked(image)
        height, width = image.shape[:2]
        self._send(image, task=0)
        what = f"for a {width} x {height} image"
        (count,) = struct.unpack("<I", self._read(4, self.image_seconds, what))
        if count not in REPLY_COUNTS:  # checked before reading: the count sizes the read
            raise self._stopped(
                f"answered {count} landmarks {what}, not one of the face mesh's counts "
                f"{REPLY_COUNTS[1:]}"
            )
        if count == 0:
            return None
        found = np.frombuffer(self._read(count * 24, self.image_seconds, what), "<f8")
        found = found.reshape(count, 3).astype(np.float64)
        if not np.isfinite(found).all():
            raise self._stopped(f"answered non-finite landmark positions {what}")
        return found

    def __call__(self, image: np.ndarray) -> np.ndarray | None:
        found = self.normalised(image)
        if found is None:
            return None
        height, width = np.asarray(image).shape[:2]
        return np.stack([found[:, 0] * width - 0.5, found[:, 1] * height - 0.5], 1)

    def close(self) -> None:
        process = getattr(self, "_process", None)
        if process is not None and process.poll() is None:
            try:
                if os.name != "nt" and not select.select([], [process.stdin], [], 1.0)[1]:
                    raise subprocess.TimeoutExpired("detector", 1.0)  # not reading: kill it
                process.stdin.write(struct.pack("<III", 0, 0, 0))
                process.stdin.close()
                process.wait(timeout=10)
            except (OSError, subprocess.TimeoutExpired):
                process.kill()
                process.wait()
        if process is not None and process.stdout:
            process.stdout.close()
        self._log.close()

    def __enter__(self) -> FaceMeshDetector:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
