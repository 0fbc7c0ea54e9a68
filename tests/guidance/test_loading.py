import shutil

import pytest

from optimizer.guidance import (
    ClipEmbedder,
    GuidanceConfig,
    ModelLoadError,
    SamSegmenter,
    SegmenterConfig,
    StableDiffusionGuidance,
)


def test_missing_and_incomplete_folders(tmp_path, offline_models):
    with pytest.raises(ModelLoadError, match="does not exist"):
        StableDiffusionGuidance(GuidanceConfig(model=str(tmp_path / "nowhere")))
    broken = tmp_path / "sd"
    shutil.copytree(offline_models["sd"], broken)
    shutil.rmtree(broken / "unet")
    with pytest.raises(ModelLoadError, match=r"incomplete: missing unet"):
        StableDiffusionGuidance(GuidanceConfig(model=str(broken)))
    (broken / "unet").mkdir()  # present but empty: the library's error, explained
    with pytest.raises(
        ModelLoadError, match="could not load the Stable Diffusion model from the local folder"
    ):
        StableDiffusionGuidance(GuidanceConfig(model=str(broken)))
    with pytest.raises(ModelLoadError, match="Segment Anything.*does not exist"):
        SamSegmenter(SegmenterConfig(model=str(tmp_path / "sam")))


def test_no_network_names_the_hub_id_and_the_way_out(monkeypatch, tmp_path):
    import huggingface_hub.constants

    # the libraries read HF_HUB_OFFLINE once at import: set the environment and their constants
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)
    try:
        import diffusers.utils.constants as diffusers_constants

        monkeypatch.setattr(diffusers_constants, "HF_HUB_OFFLINE", True, raising=False)
    except ImportError:
        pass
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))
    with pytest.raises(ModelLoadError) as info:
        StableDiffusionGuidance(GuidanceConfig(model="someone/not-downloaded-model"))
    message = str(info.value)
    assert "hub id 'someone/not-downloaded-model'" in message and "HF_HUB_OFFLINE" in message
    assert "--local-dir" in message and "make-offline-assets" in message
    with pytest.raises(ModelLoadError, match="CLIP"):
        ClipEmbedder("someone/not-a-clip")


def test_a_hub_that_cannot_be_reached_is_named_at_once(monkeypatch, tmp_path):
    """Issue 28 #2: no network and a model not in the cache was one error after about 45 s of the
    libraries' retries; now the hub is tried once (a closed port here: refused at once)."""
    import socket
    import time

    import huggingface_hub.constants

    from optimizer.guidance import loading

    with socket.socket() as probe:  # a port that nothing listens on
        probe.bind(("127.0.0.1", 0))
        closed = probe.getsockname()[1]
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    monkeypatch.setattr(huggingface_hub.constants, "ENDPOINT", f"http://127.0.0.1:{closed}")
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_CACHE", str(tmp_path / "hub"))
    loading.hub_reachable.cache_clear()
    calls = []
    start = time.perf_counter()
    with pytest.raises(
        ModelLoadError, match=r"'someone/sd' is not in the hub cache .* cannot be reached from here"
    ):
        loading.load_component("someone/sd", "Stable Diffusion", lambda: calls.append("loaded"))
    assert time.perf_counter() - start < loading.HUB_CONNECT_TIMEOUT_S + 1 and not calls
    # a model in the cache loads without the hub (the libraries fall back to it), as a folder does
    (tmp_path / "hub" / "models--someone--sd" / "snapshots" / "abc").mkdir(parents=True)
    assert loading.load_component("someone/sd", "Stable Diffusion", lambda: "loaded") == "loaded"
    assert loading.load_component(str(tmp_path), "Stable Diffusion", lambda: "folder") == "folder"
    loading.hub_reachable.cache_clear()
