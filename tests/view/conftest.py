"""What the viewer tests share: three.js from npm (installed once into a cache, as the glTF
validator is), Debian's chromium driven by Playwright, GLBs the add-on exports, a running server."""

import contextlib
import os
import shutil
import threading
from pathlib import Path

import numpy as np
import pytest

# the same bpy 4.5 exit workaround as the add-on tests: these tests make the smoke bundle (torch)
# and export GLBs in this process (reasons in tests/blender_addon/conftest.py)
from tests.blender_addon.conftest import pytest_sessionfinish, pytest_unconfigure  # noqa: F401


@pytest.fixture(scope="session")
def three_dir():
    """node_modules/three: $DIFFHEAD_THREE_DIR when set, else the pinned release installed once
    with npm (the same ``install_three`` as ``diffhead view --install-three``) into the node cache."""
    from optimizer.view.server import (
        PINNED_THREE,
        ViewerError,
        install_three,
        resolve_three,
        three_version,
    )

    if os.environ.get("DIFFHEAD_THREE_DIR"):
        return resolve_three()
    cache = Path(
        os.environ.get("DIFFHEAD_NODE_CACHE", Path.home() / ".cache" / "diffhead" / "node")
    )
    folder = cache / "node_modules" / "three"
    try:
        if not (folder / "package.json").is_file() or three_version(folder) != PINNED_THREE:
            return install_three(cache)
        return resolve_three(folder)
    except ViewerError as exc:
        pytest.skip(f"three.js {PINNED_THREE} not available from npm: {exc}")


@pytest.fixture(
    scope="module"
)  # closed with the module: open pages keep rendering (CPU) until then
def browser():
    """Headless Debian chromium through Playwright (its own browser downloads are not used)."""
    chromium = shutil.which("chromium")
    if chromium is None:
        pytest.skip(
            "chromium is not installed (Debian: apt-get install chromium; .ci/run does this as root)"
        )
    playwright = pytest.importorskip(
        "playwright.sync_api", reason="playwright is not installed (the dev extra)"
    )
    with playwright.sync_playwright() as p:
        # SwiftShader: WebGL without a GPU, the same on every machine
        launched = p.chromium.launch(
            executable_path=chromium,
            args=["--use-angle=swiftshader", "--enable-unsafe-swiftshader"],
        )
        yield launched
        launched.close()


@pytest.fixture(scope="session")
def real_bundle(tmp_path_factory, flame_partial_arrays):
    """The real FLAME topology as a bundle (its expressions move every joint, the eyes by 19-26 mm)."""
    from tests.blender_addon.engine_reference import write_head_arrays_bundle

    return write_head_arrays_bundle(flame_partial_arrays, tmp_path_factory.mktemp("real") / "real")


@pytest.fixture(scope="session", params=["stand-in", "real topology"])
def bundle(request):
    """The bundles the viewer is tested on: the optimiser's smoke bundle (stand-in head) and the
    real FLAME topology (skipped where ../shared is absent)."""
    return request.getfixturevalue("smoke_bundle" if request.param == "stand-in" else "real_bundle")


@pytest.fixture(scope="session")
def talk_sequence(tmp_path_factory, bundle):
    """A FLAME sequence (6 frames, 30 fps) that moves every joint, the root included."""
    from diffhead_formats.bundle import load_avatar

    E = load_avatar(bundle).num_expression
    T = 6
    rng = np.random.default_rng(5)
    expression = (rng.normal(size=(T, E)) * 1.2).astype(np.float32)
    pose = (rng.normal(size=(T, 5, 3)) * 0.2).astype(np.float32)
    pose[:, 2, 0] = np.linspace(0, 0.35, T)  # the jaw opens
    path = tmp_path_factory.mktemp("sequence") / "talk.npz"
    np.savez(path, expression=expression, pose=pose.reshape(T, 15), fps=np.float32(30))
    return path


@pytest.fixture(scope="session")
def exported(tmp_path_factory, bundle, talk_sequence):
    """``{"static": GLB, "animated": GLB}`` of the bundle, exported with the add-on
    (``blender_addon.batch``: import the bundle, ``export.export_avatar``) in this process."""
    pytest.importorskip("bpy")
    from blender_addon.command_line import main

    out = tmp_path_factory.mktemp("glb")
    files = {"static": out / "zombie.glb", "animated": out / "talk.glb"}
    assert main(["export", str(bundle), "--format", "glb", "--out", str(files["static"])]) == 0
    assert (
        main(
            [
                "export",
                str(bundle),
                "--format",
                "glb",
                "--out",
                str(files["animated"]),
                "--sequence",
                str(talk_sequence),
            ]
        )
        == 0
    )
    return files


@contextlib.contextmanager
def running(glb, three_dir, sequence=None):
    """A ViewerServer on a free port, serving from a thread."""
    from optimizer.view.server import ViewerServer

    server = ViewerServer(glb, three_dir, sequence=sequence, port=0)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield server
    finally:
        server.shutdown()
        server.server_close()
        thread.join(10)


def open_page(browser, url, size=(900, 700)):
    """A page at ``url`` whose ``window.diffhead.ready`` has resolved (its error, if it rejected)."""
    page = browser.new_page(viewport={"width": size[0], "height": size[1]})
    messages = []
    page.on("console", lambda m: messages.append(f"{m.type}: {m.text}"))
    page.on("pageerror", lambda e: messages.append(f"pageerror: {e}"))
    page.goto(url)
    page.wait_for_function("() => window.diffhead && window.diffhead.ready")
    outcome = page.evaluate(
        "() => window.diffhead.ready.then(() => 'ok', (e) => String(e && e.stack || e))"
    )
    assert outcome == "ok", f"{outcome}\n" + "\n".join(messages)
    page.messages = messages
    return page
