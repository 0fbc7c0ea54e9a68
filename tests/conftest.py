from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
FLAME_PARTIAL = SHARED / "data" / "flame2023-open-partial" / "flame2023_open_partial.npz"
RINGNET_STATIC = SHARED / "data" / "ringnet-landmarks" / "flame_static_embedding.pkl"


@pytest.fixture(scope="session")
def standin_path(tmp_path_factory) -> Path:
    from optimizer.head.standin import write_standin_head

    return write_standin_head(tmp_path_factory.mktemp("assets") / "head.pkl")


@pytest.fixture
def one_thread():
    """torch on one CPU thread for the test. Multi-threaded kernels add floats in an order that
    depends on the threads (differences of 1e-7), and on a loaded machine a hundred optimiser
    steps carried them to IoUs from 0.938 to 0.973 in one test; with one thread a run is bit for
    bit reproducible, which is what resuming must preserve and a threshold may rely on."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="session")
def offline_models(tmp_path_factory) -> dict:
    """Tiny random-weight SD / SAM / CLIP folders, as `diffhead make-offline-assets` writes them."""
    from optimizer.guidance.offline_models import write_offline_models

    return write_offline_models(tmp_path_factory.mktemp("models"))


@pytest.fixture(scope="session")
def tiny_guidance(offline_models):
    from optimizer.guidance import GuidanceConfig, StableDiffusionGuidance

    return StableDiffusionGuidance(
        GuidanceConfig(model=str(offline_models["sd"]), tiny_vae=str(offline_models["taesd"]))
    )


@pytest.fixture(scope="session")
def standin(standin_path):
    from optimizer import load_head_model

    return load_head_model(standin_path)


def _require(path: Path) -> Path:
    if not path.is_file():
        pytest.skip(f"reference data not available: {path} (../shared is absent in a user's clone)")
    return path


@pytest.fixture(scope="session")
def flame_partial() -> dict:
    """The real FLAME 2023 Open topology and mean shape (partial extract in ../shared)."""
    with np.load(_require(FLAME_PARTIAL)) as z:
        return {k: z[k] for k in z.files}


@pytest.fixture(scope="session")
def flame_partial_embedding(flame_partial, tmp_path_factory):
    """The extract's own 105-point MediaPipe embedding (the FLAME site's, in its file format)
    as a LandmarkEmbedding on the real mesh's vertices."""
    from optimizer.landmarks.embedding import load_landmark_embedding

    path = tmp_path_factory.mktemp("embedding") / "mediapipe_landmark_embedding.npz"
    np.savez(
        path,
        **{k: flame_partial[k] for k in ("lmk_face_idx", "lmk_b_coords", "landmark_indices")},
    )
    return load_landmark_embedding(path, flame_partial["faces"].astype(np.int64))


@pytest.fixture(scope="session")
def astronaut() -> Path:
    """scikit-image's astronaut photograph (NASA, public domain), a real face, from the
    installed wheel (the dev extra); skipped where scikit-image is not installed."""
    import importlib.util

    spec = importlib.util.find_spec("skimage")
    if spec is None or not spec.submodule_search_locations:
        pytest.skip("scikit-image (the dev extra) is not installed: no real photograph")
    path = Path(list(spec.submodule_search_locations)[0]) / "data" / "astronaut.png"
    if not path.is_file():
        pytest.skip(f"scikit-image has no {path}")
    return path


@pytest.fixture(scope="session")
def ringnet_static() -> dict:
    import pickle

    with open(_require(RINGNET_STATIC), "rb") as fh:
        return pickle.load(fh, encoding="latin1")


@pytest.fixture(scope="session")
def flame_partial_arrays(flame_partial):
    """The real FLAME mesh as HeadArrays (:func:`real_flame_arrays`)."""
    return real_flame_arrays(flame_partial)


def real_flame_arrays(flame_partial: dict):
    """The real FLAME mesh as HeadArrays, with the parts the extract lacks filled in
    synthetically: 10 smooth expression components, pose correctives, a joint regressor
    (the root partly on lower-neck vertices, as a FLAME regressor may be) and skinning.
    UVs: the head layout, as ``load_head_model`` gives a FLAME file without UVs. A plain
    function too, for the scripts under ``tests/tools``."""
    from optimizer.head.flame_file import FLAME_JOINT_NAMES, HeadArrays
    from optimizer.head.regions import derive_regions
    from optimizer.head.uv_layout import flame_head_layout

    rng = np.random.default_rng(0)
    v = flame_partial["v_template"].astype(np.float64)
    f = flame_partial["faces"].astype(np.int64)
    V = len(v)
    regions = derive_regions(v, f)
    left, right = regions["left_eyeball"], regions["right_eyeball"]
    head = ~regions["eyeballs"]
    J_regressor = np.zeros((5, V))
    lower = np.flatnonzero(regions["lower_neck"])

    def nearest(point, k=20):
        d = np.where(head, np.linalg.norm(v - point, axis=1), np.inf)
        return np.argsort(d)[:k]

    neck_ring = nearest([0.0, -0.09, -0.03], 40)
    jaw = nearest([0.0, -0.03, -0.01])
    for j, idx in enumerate(
        [
            np.concatenate([lower, neck_ring]),
            neck_ring,
            jaw,
            np.flatnonzero(left),
            np.flatnonzero(right),
        ]
    ):
        J_regressor[j, idx] = 1.0 / len(idx)
    weights = np.zeros((V, 5))
    weights[left, 3] = weights[right, 4] = 1.0
    w_root = np.clip((-0.1 - v[:, 1]) / 0.05, 0, 1) * head
    w_jaw = np.clip((-0.04 - v[:, 1]) / 0.02, 0, 1) * (v[:, 2] > 0.0) * head * (1 - w_root)
    weights[:, 0], weights[:, 2] = w_root, w_jaw
    weights[:, 1] = head * (1 - w_root - w_jaw)
    freq = rng.normal(size=(46, 3)) * 20
    fields = np.sin(v @ freq.T + rng.uniform(0, 6.3, size=46))  # (V, 46) smooth scalar fields
    directions = rng.normal(size=(46, 3))
    dirs = fields[:, None, :] * directions.T[None] * 1e-3  # (V, 3, 46)
    uv_coords, uv_faces = flame_head_layout(v, f)
    return HeadArrays(
        v_template=v,
        faces=f,
        shapedirs=flame_partial["shapedirs"].astype(np.float64)[:, :, :10],
        exprdirs=dirs[:, :, :10],
        posedirs=dirs[:, :, 10:46] * 3,
        J_regressor=J_regressor,
        weights=weights,
        parents=np.array([-1, 0, 1, 1, 1]),
        joint_names=FLAME_JOINT_NAMES,
        uv_coords=uv_coords,
        uv_faces=uv_faces,
        regions=regions,
        source=str(FLAME_PARTIAL),
    ).validate()


@pytest.fixture(scope="session")
def smoke_bundle(tmp_path_factory, tiny_guidance):
    """A bundle from the optimiser (smoke sizes), geometry moved off the template so that
    identity and offsets are really baked in."""
    import torch

    from optimizer.train.loop import Trainer
    from tests.train.helpers import smoke_config

    tmp = tmp_path_factory.mktemp("bundle")
    trainer = Trainer(smoke_config(tmp), tmp / "zombie", guidance=tiny_guidance)
    with torch.no_grad():
        trainer.recipe.avatar.beta.normal_(0, 1, generator=torch.Generator().manual_seed(0))
        trainer.recipe.avatar.features.normal_(0, 0.5, generator=torch.Generator().manual_seed(1))
    return trainer.write_bundle()


@pytest.fixture(scope="session")
def face_mesh():
    """MediaPipe's face mesh in its own environment (``diffhead landmarks --install-detector``,
    which CI runs); the tests that need it skip, saying so, where it is not installed."""
    from optimizer.landmarks.detector import DetectorError, FaceMeshDetector

    try:
        detector = FaceMeshDetector()
    except DetectorError as exc:
        pytest.skip(f"the landmark detector is not installed here: {exc}")
    yield detector
    detector.close()
