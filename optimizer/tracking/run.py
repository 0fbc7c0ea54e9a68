"""One track: frames -> detected points -> a fitted FLAME sequence ``.npz``.

The detector (MediaPipe's face mesh, its child process) sees every frame; frames without a
face are left out of the fit and their parameters interpolated from their neighbours (counted
in the output). The head is a FLAME file (``--flame``) or the built-in stand-in; its landmark
embedding a file (``--landmarks``) or one built on the spot from the head's own neutral renders
by the same detector (``diffhead landmarks embed``'s method). The output is the sequence format
(``diffhead_formats.sequence``) with the tracker's own members beside ``expression`` / ``pose``
/ ``fps``: ``translation`` (T, 3), ``tracked`` (T,) bool, ``error_px`` (T,) mean reprojection
error, ``smoothing`` and, when the identity is fitted, ``shape``.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np

from diffhead_formats.protocol import DONE, PROGRESS

from .fit import OVAL, TrackConfig, fit_frames
from .frames import MAX_FRAMES, open_frames

__all__ = ["TrackResult", "track", "head_and_embedding", "interpolate_missing"]


@dataclasses.dataclass
class TrackResult:
    path: Path
    frames: int
    tracked: int
    fps: float | None
    error_px: float  # mean reprojection error over tracked frames and fitted points
    detect_fps: float
    fit_fps: float
    embedding: str  # where the landmark embedding came from


def bundle_head_arrays(folder: str):
    """An avatar bundle's head as HeadArrays: its neutral mesh (the identity baked in), its
    expression basis, correctives, joints and skinning; no identity components to fit."""
    from diffhead_formats.bundle import read_bundle
    from diffhead_formats.constants import JOINT_NAMES

    from ..head.flame_file import HeadArrays
    from ..head.regions import derive_regions

    rig = read_bundle(folder).rig
    v = rig["v_template"].astype(np.float64)
    faces = rig["f"].astype(np.int64)
    parents = rig["kintree_table"][0].astype(np.int64)
    parents[0] = -1
    return HeadArrays(
        v_template=v,
        faces=faces,
        shapedirs=np.zeros((len(v), 3, 0)),
        exprdirs=rig["shapedirs"].astype(np.float64),
        posedirs=rig["posedirs"].astype(np.float64),
        J_regressor=rig["J_regressor"].astype(np.float64),
        weights=rig["weights"].astype(np.float64),
        parents=parents,
        joint_names=tuple(JOINT_NAMES),
        uv_coords=rig["vt"].astype(np.float64),
        uv_faces=rig["ft"].astype(np.int64),
        regions=derive_regions(v, faces),
        source=str(folder),
    ).validate()


def head_and_embedding(
    flame: str | None, landmarks: str | None, detector, say=print, bundle: str | None = None
):
    """The head's arrays (regions derived) and its embedding with the pupils: the head a
    bundle's, a FLAME file's or the stand-in's; the embedding a file's, the bundle's own, or
    built by ``detector`` on the neutral head."""
    from ..head.mesh import connected_components
    from ..head.model import head_model_from_arrays, load_head_model
    from ..landmarks.embedding import LandmarkEmbedding, load_landmark_embedding

    bundle_landmarks = None
    if bundle is not None:
        from diffhead_formats.bundle import read_bundle

        arrays = bundle_head_arrays(bundle)
        bundle_landmarks = read_bundle(bundle).meta.get("landmarks")
    elif flame is None:
        from ..head.standin import standin_head_arrays

        arrays = head_model_from_arrays(standin_head_arrays()).arrays
    else:
        arrays = load_head_model(flame).arrays
    if landmarks is not None:
        embedding, source = load_landmark_embedding(landmarks, arrays.faces), str(landmarks)
    elif bundle_landmarks:
        embedding = LandmarkEmbedding(
            np.asarray(bundle_landmarks["vertices"], np.int64),
            np.asarray(bundle_landmarks["barycentric"], np.float64),
            np.asarray(bundle_landmarks["mediapipe"], np.int64),
        )
        source = "the bundle's own"
    else:
        from ..landmarks.embed import build_embedding

        say("diffhead track: building the head's landmark embedding (the detector on 7 views)")
        built, _ = build_embedding(arrays.v_template, arrays.faces, detector)
        embedding = built.on_vertices(arrays.faces)
        source = "built from the head's neutral renders"
    eyeballs = arrays.regions.get("eyeballs")
    if eyeballs is not None and eyeballs.any():
        labels = connected_components(arrays.faces, arrays.num_vertices)
        embedding = embedding.with_pupils(arrays.v_template, eyeballs, labels)
    return arrays, embedding, source


class _ProgressEvents:
    """The protocol's ``progress`` events of a track, at most a few a second: ``iteration`` of
    ``total`` frames detected or fit steps done, its rate and ETA."""

    def __init__(self, send) -> None:
        self.send = send
        self.phase, self.started, self.last = None, 0.0, 0.0

    def __call__(self, phase: str, done: int, total: int) -> None:
        if self.send is None:
            return
        now = time.perf_counter()
        if phase != self.phase:
            self.phase, self.started, self.last = phase, now, 0.0
        if now - self.last < 0.25 and done < total:
            return
        self.last = now
        elapsed = now - self.started
        rate = done / elapsed if elapsed > 0.05 else 0.0  # none yet at a phase's first event
        self.send(
            {
                "event": PROGRESS,
                "phase": phase,
                "iteration": int(done),
                "total": int(total),
                "it_per_s": rate,
                "eta_s": (total - done) / rate if rate > 0 else None,
            }
        )


def interpolate_missing(values: np.ndarray, tracked: np.ndarray) -> np.ndarray:
    """``values (T, ...)`` with the untracked frames linearly interpolated between the nearest
    tracked ones (held at the ends)."""
    t = np.arange(len(values))
    flat = values.reshape(len(values), -1)
    out = np.stack(
        [np.interp(t, t[tracked], flat[tracked, k]) for k in range(flat.shape[1])], axis=1
    )
    return out.reshape(values.shape).astype(values.dtype)


def track(
    source: str,
    out: str,
    config: TrackConfig,
    flame: str | None = None,
    landmarks: str | None = None,
    fps: float | None = None,
    max_frames: int = MAX_FRAMES,
    detector=None,
    say=print,
    bundle: str | None = None,
    detector_python: str | None = None,
    events=None,
) -> TrackResult:
    """Track ``source`` into the sequence ``out`` (written atomically). ``detector``: a
    :class:`~optimizer.landmarks.detector.FaceMeshDetector` (one is started when None).
    ``events``: called with the protocol's ``progress`` events (phase ``detect``, then ``fit``)
    and its ``done`` event (``sequence``, the file written) instead of progress bars."""
    from tqdm import tqdm

    progress_events = _ProgressEvents(events)

    from diffhead_formats.sequence import FlameSequence, write_sequence

    config = config.validate()
    out = Path(out)
    if out.suffix != ".npz":
        raise ValueError(f"--out {out}: a sequence is an .npz file")
    frames = open_frames(source, fps=fps, max_frames=max_frames)
    own = detector is None
    if own:
        from ..landmarks.detector import FaceMeshDetector

        detector = FaceMeshDetector(detector_python)
    try:
        arrays, embedding, embedding_source = head_and_embedding(
            flame, landmarks, detector, say, bundle=bundle
        )
        start, points, found = time.perf_counter(), [], []
        for image in tqdm(
            frames,
            total=frames.count or None,
            desc="detect",
            unit="frame",
            mininterval=0.5,
            disable=events is not None,
        ):
            progress_events("detect", len(points) + 1, max(frames.count, len(points) + 1))
            detected = detector(image)
            found.append(detected is not None and len(detected) >= 478)
            points.append(detected if found[-1] else np.zeros((478, 2)))
        detect_seconds = time.perf_counter() - start
    finally:
        if own:
            detector.close()
    T = len(points)
    if T == 0:
        raise ValueError(f"{source}: no frames")
    tracked = np.array(found)
    if not tracked.any():
        raise ValueError(
            f"{source}: the detector found no face in any of its {T} frames; nothing written"
        )
    detected = np.stack(points)
    bar = tqdm(total=1, desc="fit", unit="step", mininterval=0.5, disable=events is not None)

    def progress(done: int, total: int) -> None:
        bar.total = total
        bar.n = done
        bar.refresh()
        progress_events("fit", done, total)

    start = time.perf_counter()
    try:
        fitted = fit_frames(arrays, embedding, detected[tracked], frames.size, config, progress)
    finally:
        bar.close()
    fit_seconds = time.perf_counter() - start
    expression = np.zeros((T, fitted.expression.shape[1]), np.float32)
    pose = np.zeros((T, 15), np.float32)
    translation = np.zeros((T, 3))
    error = np.full(T, np.nan)
    expression[tracked], pose[tracked], translation[tracked] = (
        fitted.expression,
        fitted.pose,
        fitted.translation,
    )
    used = np.array([int(i) not in OVAL for i in fitted.mediapipe])
    error[tracked] = np.nanmean(fitted.error_px[:, used], axis=1)
    if not tracked.all():
        expression = interpolate_missing(expression, tracked)
        pose = interpolate_missing(pose, tracked)
        translation = interpolate_missing(translation, tracked)
    extra = {
        "translation": translation.astype(np.float32),
        "tracked": tracked,
        "error_px": error.astype(np.float32),
        "smoothing": np.float64(config.smoothing),
        "fov": np.float64(config.fov),
    }
    if fitted.shape.size:
        extra["shape"] = fitted.shape
    sequence = FlameSequence(expression, pose, source=str(source), fps=frames.fps, name=out.stem)
    write_sequence(out, sequence, extra=extra)
    if events is not None:
        events({"event": DONE, "sequence": str(out), "frames": T, "tracked": int(tracked.sum())})
    return TrackResult(
        out,
        T,
        int(tracked.sum()),
        frames.fps,
        float(np.nanmean(error)),
        T / max(detect_seconds, 1e-9),
        int(tracked.sum()) / max(fit_seconds, 1e-9),
        embedding_source,
    )
