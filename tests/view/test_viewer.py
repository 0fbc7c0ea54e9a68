"""``diffhead view`` in a real browser: the page loads the add-on's GLB with three.js's GLTFLoader,
drives it with the FLAME formula in its own JavaScript (or plays the file's animation through
AnimationMixer), and the vertices it reads back (``SkinnedMesh.getVertexPosition`` and
``matrixWorld``) are compared with ``smplx.lbs`` on the bundle's arrays. The server's refusals
are checked over raw HTTP."""

import http.client
import io
import json
import os
import struct
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from diffhead_formats.bundle import load_avatar
from tests.view.conftest import open_page, running

TOLERANCE = 1e-5  # metres, the bound (the file is float32)


# -- the reference: smplx's LBS on the bundle's arrays ------------------------------------------------
def smplx_vertices(rig, expression, pose, translation=(0.0, 0.0, 0.0), fixed_joints=False):
    """FLAME's vertices ``(V, 3)`` for ``expression (E,)``, ``pose (15,)``, ``translation (3,)``:
    ``smplx.lbs.lbs`` on the bundle's arrays in float64 (the bundle's shapedirs are its expression
    basis; its identity is baked into v_template). ``fixed_joints``: the joints regressed from the
    neutral mesh, as an export without the expression-to-joint basis articulates, built from
    smplx's own pieces."""
    import torch
    from smplx import lbs as L

    f64 = torch.float64
    v_template = torch.tensor(rig["v_template"], dtype=f64)
    shapedirs = torch.tensor(rig["shapedirs"], dtype=f64)
    P = rig["posedirs"].shape[-1]
    posedirs = (
        torch.tensor(rig["posedirs"], dtype=f64).reshape(-1, P).T
    )  # (P, V*3), as smplx's FLAME loads it
    J_regressor = torch.tensor(rig["J_regressor"], dtype=f64)
    parents = torch.tensor(rig["kintree_table"][0].astype(np.int64))
    parents[0] = -1
    weights = torch.tensor(rig["weights"], dtype=f64)
    betas = torch.tensor(np.asarray(expression, np.float64))[None]
    theta = torch.tensor(np.asarray(pose, np.float64).reshape(1, -1))
    if not fixed_joints:
        vertices, _ = L.lbs(
            betas, theta, v_template, shapedirs, posedirs, J_regressor, parents, weights
        )
    else:
        v_shaped = v_template + L.blend_shapes(betas, shapedirs)
        joints = L.vertices2joints(J_regressor, v_template[None])
        rot = L.batch_rodrigues(theta.view(-1, 3)).view(1, -1, 3, 3)
        feature = (rot[:, 1:] - torch.eye(3, dtype=f64)).view(1, -1)
        v_posed = v_shaped + torch.matmul(feature, posedirs).view(1, -1, 3)
        _, A = L.batch_rigid_transform(rot, joints, parents, dtype=f64)
        T = torch.matmul(weights[None], A.view(1, len(parents), 16)).view(1, -1, 4, 4)
        homogeneous = torch.cat([v_posed, torch.ones_like(v_posed[..., :1])], -1)
        vertices = torch.matmul(T, homogeneous[..., None])[:, :, :3, 0]
    return vertices[0].numpy() + np.asarray(translation, np.float64)


def page_vertices(page):
    return np.array(
        page.evaluate("() => Array.from(window.diffhead.vertices())"), np.float64
    ).reshape(-1, 3)


def correspondence(page, rig):
    """Index of each page vertex in the bundle (importers split vertices along UV seams), from
    the neutral rest positions."""
    from scipy.spatial import cKDTree

    page.evaluate("() => window.diffhead.setParams({})")
    distance, index = cKDTree(rig["v_template"].astype(np.float64)).query(page_vertices(page))
    assert distance.max() < TOLERANCE and len(np.unique(index)) == len(rig["v_template"]), (
        distance.max()
    )
    return index


def page_info(page):
    return page.evaluate("() => window.diffhead.info()")


def set_params(page, expression, pose, translation=(0.0, 0.0, 0.0)):
    page.evaluate("(p) => window.diffhead.setParams(p)", _params(expression, pose, translation))


def _samples(E, root, n=4, seed=11):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        pose = rng.normal(size=(5, 3)) * 0.3
        translation = rng.normal(size=3) * 0.05 if root else np.zeros(3)
        if not root:
            pose[0] = 0.0
        yield rng.normal(size=E), pose.reshape(15), translation


@pytest.fixture(scope="module")
def bundle_page(browser, three_dir, bundle, talk_sequence):
    """``diffhead view BUNDLE --sequence SEQ``: the server's own ``serve`` (it exports the bundle
    to a temporary GLB with the add-on in a child process), and the page it serves."""
    pytest.importorskip("bpy")
    from optimizer.view.server import serve

    started, failed = [], []

    def run():
        try:
            serve(
                bundle,
                port=0,
                sequence=talk_sequence,
                three_dir=three_dir,
                open_browser=False,
                ready=started.append,
            )
        except Exception as exc:  # shown by the assertion below
            failed.append(exc)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 300
    while not started and thread.is_alive() and time.monotonic() < deadline:
        time.sleep(0.1)
    assert started, f"diffhead view did not start serving the bundle: {failed}"
    server = started[0]
    page = open_page(browser, server.url)
    yield page, server
    page.close()
    server.shutdown()
    thread.join(30)
    assert (
        not thread.is_alive() and not server.glb_path.exists()
    )  # the temporary GLB is removed on exit


def _judge(what, exact, fixed, info):
    """Within TOLERANCE of smplx.lbs (``fixed``, LBS with the joints left at neutral, is printed:
    what the file's joint translations correct)."""
    print(
        f"{what} vs smplx.lbs: {exact:.2g} m (vs LBS with the joints fixed at neutral: {fixed:.2g} m)"
    )
    assert info["hasRig"]  # the exporter writes extras.diffhead_rig
    if not info["clipFrames"]:  # (an animated file's nodes hold frame 0)
        assert (
            info["restMismatch"] < 1e-6
        )  # a static file's rest translations are J0_j - J0_parent of its extras
    assert exact < TOLERANCE


def _errors(page, rig, index, frames):
    """Largest distances of the page's vertices from smplx.lbs, exact and with fixed joints, over
    ``frames``: (js, expression, pose, translation) with ``js`` the call that sets the frame."""
    exact = fixed = 0.0
    for js, arg, expression, pose, translation in frames:
        page.evaluate(js, arg)
        got = page_vertices(page)
        exact = max(
            exact, np.abs(got - smplx_vertices(rig, expression, pose, translation)[index]).max()
        )
        fixed = max(
            fixed,
            np.abs(
                got - smplx_vertices(rig, expression, pose, translation, fixed_joints=True)[index]
            ).max(),
        )
    return exact, fixed


SET_PARAMS = "(p) => window.diffhead.setParams(p)"


def _params(expression, pose, translation):
    return {
        "expression": [float(x) for x in expression],
        "pose": [float(x) for x in np.ravel(pose)],
        "translation": [float(x) for x in translation],
    }


# -- (1) a static GLB driven by the page's formula ----------------------------------------------------
@pytest.mark.parametrize(
    "root", [False, True], ids=["neck-jaw-eyes", "with-root-rotation-and-translation"]
)
def test_static_glb_driven_by_the_page_formula_matches_smplx(bundle_page, bundle, root):
    page, _ = bundle_page
    rig = load_avatar(bundle).rig
    index = correspondence(page, rig)
    samples = list(_samples(rig["shapedirs"].shape[2], root=root, seed=11 + root))
    exact, fixed = _errors(page, rig, index, [(SET_PARAMS, _params(*s), *s) for s in samples])
    _judge(
        f"{Path(bundle).name}: static GLB, page formula, {len(samples)} random samples ({'root rotated and translated' if root else 'root at rest'})",
        exact,
        fixed,
        page_info(page),
    )


# -- (3) a FLAME sequence played by the page's formula ----------------------------------------------
def test_sequence_played_by_the_page_formula_matches_smplx_at_every_frame(
    bundle_page, bundle, talk_sequence
):
    from diffhead_formats.sequence import load_sequence

    page, _ = bundle_page
    rig = load_avatar(bundle).rig
    seq = load_sequence(talk_sequence)
    index = correspondence(page, rig)
    info = page_info(page)
    assert info["sequenceFrames"] == len(seq)
    frames = [
        (
            "(t) => window.diffhead.showSequenceFrame(t)",
            t,
            seq.expression[t],
            seq.pose[t],
            np.zeros(3),
        )
        for t in range(len(seq))
    ]
    _judge(
        f"{Path(bundle).name}: sequence ({len(seq)} frames, root moving) through the page formula",
        *_errors(page, rig, index, frames),
        info,
    )


# -- (2) an animated GLB played through AnimationMixer -------------------------------------------------
def test_animated_glb_played_by_animation_mixer_matches_smplx_at_every_frame(
    browser, three_dir, exported, bundle, talk_sequence
):
    from diffhead_formats.sequence import load_sequence

    rig = load_avatar(bundle).rig
    seq = load_sequence(talk_sequence)
    with running(exported["animated"], three_dir) as server:
        page = open_page(browser, server.url)
        index = correspondence(page, rig)
        info = page_info(page)
        assert info["clipFrames"] == len(seq)
        times = [page.evaluate("(t) => window.diffhead.playClip(t)", t) for t in range(len(seq))]
        assert np.allclose(times, np.arange(len(seq)) / 30, atol=1e-4)
        frames = [
            ("(t) => window.diffhead.playClip(t)", t, seq.expression[t], seq.pose[t], np.zeros(3))
            for t in range(len(seq))
        ]
        errors = _errors(page, rig, index, frames)
        page.close()
    _judge(
        f"{Path(bundle).name}: animated GLB through AnimationMixer, {len(seq)} frames",
        *errors,
        info,
    )


def _without_rig_description(glb, out):
    """A copy of a GLB whose nodes carry no ``diffhead_rig`` extras (as exports before issue 17)."""
    data = Path(glb).read_bytes()
    length = struct.unpack_from("<I", data, 12)[0]
    gltf = json.loads(data[20 : 20 + length])
    for node in gltf["nodes"]:
        node.get("extras", {}).pop("diffhead_rig", None)
    text = json.dumps(gltf).encode()
    text += b" " * (-len(text) % 4)
    rest = data[20 + length :]
    out.write_bytes(
        b"glTF"
        + struct.pack("<II", 2, 12 + 8 + len(text) + len(rest))
        + struct.pack("<II", len(text), 0x4E4F534A)
        + text
        + rest
    )
    return out


def test_a_glb_without_the_rig_description_is_shown_with_its_joints_fixed(
    browser, three_dir, exported, bundle, tmp_path
):
    """An older export (no extras.diffhead_rig): the page says so and drives it with dJ = 0, which
    is LBS with the joints at their neutral place."""
    rig = load_avatar(bundle).rig
    with running(
        _without_rig_description(exported["static"], tmp_path / "old.glb"), three_dir
    ) as server:
        page = open_page(browser, server.url)
        assert not page_info(page)["hasRig"] and "no diffhead_rig extras" in page.inner_text(
            "#status"
        )
        index = correspondence(page, rig)
        samples = list(_samples(rig["shapedirs"].shape[2], root=True, seed=13))
        exact, fixed = _errors(page, rig, index, [(SET_PARAMS, _params(*x), *x) for x in samples])
        page.close()
    print(
        f"{Path(bundle).name}: GLB without diffhead_rig, page formula vs LBS with the joints fixed: {fixed:.2g} m "
        f"(vs smplx.lbs: {exact:.2g} m)"
    )
    assert fixed < TOLERANCE


# -- (4) what the page shows ----------------------------------------------------------------------
def test_the_page_shows_the_head(bundle_page, bundle):
    from PIL import Image

    page, _ = bundle_page
    E = load_avatar(bundle).num_expression
    pose = np.zeros(15)
    pose[6], pose[4] = 0.3, 0.4
    set_params(page, np.linspace(-1, 1, E), pose)
    page.evaluate("() => window.diffhead.render()")
    png = page.locator("#view canvas").screenshot()
    if os.environ.get("DIFFHEAD_VIEW_SCREENSHOT"):  # to look at it
        Path(os.environ["DIFFHEAD_VIEW_SCREENSHOT"]).write_bytes(png)
    shot = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), np.float64)
    background = np.array([0xD9, 0xDC, 0xE0], np.float64)
    head = np.abs(shot - background).max(-1) > 12
    h, w = head.shape
    centre = head[h // 4 : 3 * h // 4, w // 4 : 3 * w // 4]
    print(
        f"{Path(bundle).name}: screenshot {w}x{h}: pixel std {shot.std():.1f}, head pixels {head.mean():.1%} (centre {centre.mean():.1%})"
    )
    assert shot.std() > 10 and 0.05 < head.mean() < 0.9 and centre.mean() > 0.3
    assert (
        len(np.unique(shot[head].round(), axis=0)) > 50
    )  # shaded and textured, not one flat colour
    controls = page.evaluate(
        "() => [...document.querySelectorAll('#expression input, #pose input')].length"
    )
    assert controls >= min(10, E) + 7


def test_the_page_controls_drive_the_head(bundle_page, bundle):
    """The sliders, Neutral and Play sequence, as a user clicks them (no page error on the way)."""
    page, _ = bundle_page
    page.evaluate("() => window.diffhead.neutral()")
    rest = page_vertices(page)
    jaw = page.locator("#pose input").first  # jaw open, degrees
    jaw.fill("25")
    jaw.dispatch_event("input")
    opened = page_vertices(page)
    rig = load_avatar(bundle).rig
    index = correspondence(page, rig)  # (back at neutral)
    pose = np.zeros(15)
    pose[6] = np.radians(25)
    moved = np.abs(
        opened - smplx_vertices(rig, np.zeros(rig["shapedirs"].shape[2]), pose)[index]
    )  # psi = 0: joints J0
    assert moved.max() < TOLERANCE and np.abs(opened - rest).max() > 1e-3
    page.click("#play")  # the timeline plays the --sequence
    page.wait_for_timeout(300)
    assert page.inner_text("#play") == "Pause" and np.abs(page_vertices(page) - rest).max() > 1e-3
    page.click("#neutral")
    assert page.inner_text("#play") == "Play"
    assert np.abs(page_vertices(page) - rest).max() < 1e-7
    assert not [m for m in page.messages if m.startswith(("pageerror", "error"))], page.messages


# -- (6) the page as a product (issue 28 #7, #8) --------------------------------------------------------
def _slider_step_close(shown, expected, step):
    """Range inputs snap to their step: the slider shows the value to within half a step."""
    return np.abs(np.asarray(shown) - np.asarray(expected)).max() <= step / 2 + 1e-9


def test_the_timeline_scrubs_plays_and_the_sliders_follow_the_sequence(
    bundle_page, bundle, talk_sequence
):
    from diffhead_formats.sequence import load_sequence

    page, _ = bundle_page
    seq = load_sequence(talk_sequence)
    rig = load_avatar(bundle).rig
    index = correspondence(page, rig)
    page.select_option("#source", "sequence")
    assert page.evaluate("() => window.diffhead.timeline()") == {
        "source": "sequence",
        "frame": 0,
        "frames": len(seq),
        "playing": False,
    }
    scrub = page.locator("#scrub")
    scrub.fill("3")
    scrub.dispatch_event("input")
    assert page.inner_text("#frame") == f"4 / {len(seq)}"
    shown = page.evaluate("() => window.diffhead.sliderValues()")
    n = len(shown["expression"])
    assert n == min(10, rig["shapedirs"].shape[2])
    assert _slider_step_close(shown["expression"], seq.expression[3][:n], 0.01)
    jaw_open = shown["pose"][0]  # the first pose slider: jaw open, in whole degrees
    assert abs(np.degrees(jaw_open) - np.degrees(seq.pose[3][6])) <= 0.5 + 1e-6
    exact = np.abs(
        page_vertices(page)
        - smplx_vertices(rig, seq.expression[3], seq.pose[3], np.zeros(3))[index]
    ).max()
    assert exact < TOLERANCE
    page.click("#play")
    assert page.inner_text("#play") == "Pause"
    page.wait_for_timeout(400)  # at 30 fps, about 12 frames: the 6 frames loop
    playing = page.evaluate("() => window.diffhead.timeline()")
    assert (
        playing["playing"] and page.inner_text("#frame") == f"{playing['frame'] + 1} / {len(seq)}"
    )
    page.keyboard.press("Space")  # pause, from the keyboard
    assert (
        page.inner_text("#play") == "Play"
        and not page.evaluate("() => window.diffhead.timeline()")["playing"]
    )
    frame = page.evaluate("() => window.diffhead.timeline()")["frame"]
    shown = page.evaluate(
        "() => window.diffhead.sliderValues()"
    )  # the sliders show the frame that stayed
    assert _slider_step_close(shown["expression"], seq.expression[frame][:n], 0.01)


def test_the_sliders_follow_the_files_own_clip(browser, three_dir, exported, talk_sequence):
    from diffhead_formats.sequence import load_sequence

    seq = load_sequence(talk_sequence)
    with running(exported["animated"], three_dir) as server:
        page = open_page(browser, server.url)
        assert page.evaluate("() => window.diffhead.timeline()")["source"] == "clip"
        for t in (1, 4):
            page.evaluate("(t) => window.diffhead.playClip(t)", t)
            read = page.evaluate(
                "() => window.diffhead.shownParams()"
            )  # the bones and weights read back
            assert np.abs(np.asarray(read["expression"]) - seq.expression[t]).max() < 1e-5
            assert np.abs(np.asarray(read["pose"]) - seq.pose[t].ravel()).max() < 1e-5
            shown = page.evaluate("() => window.diffhead.sliderValues()")
            assert _slider_step_close(
                shown["expression"], seq.expression[t][: len(shown["expression"])], 0.01
            )
            assert page.inner_text("#frame") == f"{t + 1} / {len(seq)}"
        page.close()


def _glb_counts(path):
    """(vertices, triangles, morph targets, joints) of a GLB's document, summed over its primitives."""
    data = Path(path).read_bytes()
    gltf = json.loads(data[20 : 20 + struct.unpack_from("<I", data, 12)[0]])
    vertices = triangles = targets = 0
    for mesh in gltf["meshes"]:
        for primitive in mesh["primitives"]:
            vertices += gltf["accessors"][primitive["attributes"]["POSITION"]]["count"]
            triangles += gltf["accessors"][primitive["indices"]]["count"] // 3
            targets += len(primitive.get("targets", []))
    return vertices, triangles, targets, len(gltf["skins"][0]["joints"])


def test_stats_view_toggles_and_the_count_box(browser, three_dir, exported, bundle):
    from PIL import Image

    E = load_avatar(bundle).num_expression
    with running(exported["static"], three_dir) as server:
        page = open_page(browser, server.url)
        stats = page.evaluate("() => window.diffhead.stats()")
        assert (
            stats["vertices"],
            stats["triangles"],
            stats["morphTargets"],
            stats["bones"],
        ) == _glb_counts(exported["static"])
        assert f"{stats['vertices']:,} vertices" in page.inner_text("#stats")
        assert "drag: orbit" in page.inner_text("#hint") and page.is_hidden("#loading")

        def shot():
            page.evaluate("() => window.diffhead.render()")
            return np.asarray(
                Image.open(io.BytesIO(page.locator("#view canvas").screenshot())).convert("RGB"),
                np.float64,
            )

        plain = shot()
        assert page.evaluate("() => window.diffhead.view()") == {
            "wireframe": False,
            "grid": False,
            "axes": False,
            "lighting": "studio",
            "environment": True,
        }
        page.check("#wireframe")
        page.check("#grid")
        page.check("#axes")
        page.select_option("#lighting", "flat")
        assert page.evaluate("() => window.diffhead.view()") == {
            "wireframe": True,
            "grid": True,
            "axes": True,
            "lighting": "flat",
            "environment": False,
        }
        assert np.abs(shot() - plain).max(-1).mean() > 0.01 * 255 / 255  # the picture changed
        for box in ("#wireframe", "#grid", "#axes"):
            page.uncheck(box)
        page.select_option("#lighting", "studio")
        assert np.abs(shot() - plain).max() < 2  # and back
        page.fill("#count", "99")  # more than the file has: the box says what is shown
        page.dispatch_event("#count", "change")
        assert page.input_value("#count") == str(E)
        assert page.locator("#expression input").count() == E
        labels = page.eval_on_selector_all(
            "#expression label", "els => els.map(e => e.textContent)"
        )
        # the stand-in's components by their names, FLAME's (no names) by their index
        from diffhead_formats.bundle import read_bundle

        names = read_bundle(bundle).expression_names
        assert labels[:2] == (names[:2] if names else ["expression 0", "expression 1"])
        assert "morph target Exp000" in page.get_attribute("#expression .row", "title")
        canvas = page.locator("#view canvas").bounding_box()
        page.mouse.move(canvas["x"] + canvas["width"] / 2, canvas["y"] + canvas["height"] / 2)
        page.mouse.down()
        page.mouse.move(canvas["x"] + canvas["width"] / 2 + 40, canvas["y"] + canvas["height"] / 2)
        page.mouse.up()
        assert "faded" in page.get_attribute("#hint", "class")  # the hint goes once the user orbits
        assert not [m for m in page.messages if m.startswith(("pageerror", "error"))], page.messages
        page.close()


def test_the_screenshot_and_download_buttons_save_files(browser, three_dir, exported, tmp_path):
    from PIL import Image

    with running(exported["static"], three_dir) as server:
        page = open_page(browser, server.url)
        with page.expect_download() as shot:
            page.click("#screenshot")
        assert shot.value.suggested_filename == "zombie.png"
        shot.value.save_as(tmp_path / "shot.png")
        with Image.open(tmp_path / "shot.png") as image:
            assert image.format == "PNG" and min(image.size) > 100
        with page.expect_download() as glb:
            page.click("#download")
        assert glb.value.suggested_filename == "zombie.glb"
        glb.value.save_as(tmp_path / "saved.glb")
        assert (tmp_path / "saved.glb").read_bytes() == Path(exported["static"]).read_bytes()
        page.close()


DROP = """async ([name, base64]) => {
  const bytes = Uint8Array.from(atob(base64), (c) => c.charCodeAt(0));
  const data = new DataTransfer();
  data.items.add(new File([bytes], name));
  document.getElementById('view').dispatchEvent(new DragEvent('drop', { dataTransfer: data, bubbles: true, cancelable: true }));
  await window.diffhead.dropped;
  return window.diffhead.info();
}"""


def _drop(page, path, name=None):
    import base64

    return page.evaluate(
        DROP, [name or Path(path).name, base64.b64encode(Path(path).read_bytes()).decode()]
    )


def test_a_dropped_glb_and_npz_are_shown_and_a_bad_one_is_named(
    browser, three_dir, exported, bundle, talk_sequence, tmp_path
):
    from diffhead_formats.sequence import load_sequence

    seq = load_sequence(talk_sequence)
    rig = load_avatar(bundle).rig
    with running(exported["static"], three_dir) as server:
        page = open_page(browser, server.url)
        assert page.is_visible("#no-animation")
        info = _drop(page, exported["animated"], "talk.glb")  # a GLB with its clip
        assert (
            info["name"] == "talk"
            and info["clipFrames"] == len(seq)
            and page.inner_text("#title") == "talk"
        )
        assert page.evaluate("() => window.diffhead.timeline()")["source"] == "clip"
        info = _drop(
            page, talk_sequence, "talk.npz"
        )  # a FLAME sequence, read by the server's one reader
        assert info["sequenceFrames"] == len(seq)
        assert page.evaluate("() => window.diffhead.timeline()") == {
            "source": "sequence",
            "frame": 0,
            "frames": len(seq),
            "playing": False,
        }
        index = correspondence(page, rig)
        page.evaluate("(t) => window.diffhead.showSequenceFrame(t)", 2)
        exact = np.abs(
            page_vertices(page)
            - smplx_vertices(rig, seq.expression[2], seq.pose[2], np.zeros(3))[index]
        ).max()
        assert exact < TOLERANCE
        bad = tmp_path / "bad.npz"
        np.savez(bad, expression=np.zeros((3, 4)), pose=np.zeros((3, 15)), fps=np.float32(-1))
        with pytest.raises(Exception, match="fps"):
            _drop(page, bad)
        assert "could not open bad.npz" in page.inner_text(
            "#status"
        ) and "bad.npz: 'fps'" in page.inner_text("#status")
        with pytest.raises(Exception, match="open a .glb"):
            _drop(page, bad, "notes.txt")
        assert (
            page.evaluate("() => window.diffhead.info()")["name"] == "talk"
        )  # what was shown stays
        page.close()


def test_post_sequence_takes_only_the_pages_own_npz(tmp_path, talk_sequence):
    """POST /sequence: this origin's octet-stream .npz only, bounded, the error naming the file."""
    import http.client

    from optimizer.view.server import MAX_SEQUENCE_BYTES

    glb = _tiny_glb(tmp_path / "m.glb")
    with running(glb, _fake_three(tmp_path / "three")) as server:

        def post(
            body,
            content_type="application/octet-stream",
            host=None,
            path="/sequence?name=talk.npz",
            length=None,
        ):
            connection = http.client.HTTPConnection("127.0.0.1", server.port, timeout=30)
            connection.putrequest("POST", path, skip_host=True)
            connection.putheader("Host", host or f"127.0.0.1:{server.port}")
            connection.putheader("Content-Type", content_type)
            connection.putheader("Content-Length", str(len(body) if length is None else length))
            connection.endheaders()
            connection.send(body)
            response = connection.getresponse()
            return response.status, response.read().decode()

        data = Path(talk_sequence).read_bytes()
        status, body = post(data)
        assert (
            status == 200
            and json.loads(body)["source"] == "talk.npz"
            and len(json.loads(body)["pose"]) == 6
        )
        assert (
            post(data, content_type="application/x-www-form-urlencoded")[0] == 415
        )  # a plain form from another site
        assert post(data, host="evil.example:80")[0] == 403
        assert post(data, path="/elsewhere")[0] == 404
        assert post(b"", length=MAX_SEQUENCE_BYTES + 1)[0] == 413
        status, body = post(b"not a zip")
        assert status == 400 and "talk.npz" in body and "diffhead-view-drop" not in body


# -- (5) the server's refusals ------------------------------------------------------------------------
def _tiny_glb(path):
    """The smallest valid GLB (a JSON chunk): enough for the server, which checks the header only."""
    body = json.dumps({"asset": {"version": "2.0"}}).encode().ljust(28, b" ")
    path.write_bytes(
        b"glTF"
        + struct.pack("<II", 2, 12 + 8 + len(body))
        + struct.pack("<II", len(body), 0x4E4F534A)
        + body
    )
    return path


def _fake_three(folder):
    for name in (
        "build/three.module.js",
        "examples/jsm/loaders/GLTFLoader.js",
        "examples/jsm/controls/OrbitControls.js",
        "examples/jsm/environments/RoomEnvironment.js",
    ):
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        (folder / name).write_text("export {};\n")
    (folder / "package.json").write_text('{"version": "0.0.0-test"}')
    (folder / "secret.js").write_text("a file beside build/ that is not served")
    return folder


def _get(server, path, host=None):
    connection = http.client.HTTPConnection("127.0.0.1", server.port, timeout=10)
    connection.putrequest("GET", path, skip_host=True)  # the raw path: no client-side normalisation
    connection.putheader("Host", host or f"127.0.0.1:{server.port}")
    connection.endheaders()
    response = connection.getresponse()
    body = response.read()
    connection.close()
    return response.status, response.getheader("Content-Type"), body


def test_server_serves_the_page_the_file_and_three_and_nothing_else(tmp_path):
    glb = _tiny_glb(tmp_path / "head.glb")
    three = _fake_three(tmp_path / "node_modules" / "three")
    (tmp_path / "outside.js").write_text("outside")
    with running(glb, three) as server:
        assert server.url.startswith("http://127.0.0.1:")
        status, kind, body = _get(server, "/")
        assert (
            status == 200
            and kind.startswith("text/html")
            and b'"three": "/three/build/three.module.js"' in body
        )
        assert _get(server, "/model.glb")[::2] == (200, glb.read_bytes())
        assert _get(server, "/three/build/three.module.js")[:2] == (
            200,
            "text/javascript; charset=utf-8",
        )
        assert _get(server, "/static/flame_rig.js")[0] == 200
        assert _get(server, "/sequence.json")[0] == 404  # none given
        for path in (
            "/../outside.js",
            "/three/../../outside.js",
            "/three/build/../../../outside.js",
            "/three/%2e%2e/%2e%2e/outside.js",
            "/static/../server.py",
            "/three/build/..%2f..%2fsecret.js",
            "/three/build/..\\..\\secret.js",
        ):
            status, _, body = _get(server, path)
            assert status == 403 and b"outside" not in body and b"not served" not in body, path
        for path in (
            "/three/secret.js",
            "/three/package.json",
            "/static/server.py",
            "/etc/passwd",
            "/static/",
        ):
            assert _get(server, path)[0] == 404, path
        assert (
            _get(server, "/", host="evil.example:80")[0] == 403
        )  # DNS rebinding: another site's name


def test_server_binds_127_0_0_1_only(tmp_path, capsys):
    from optimizer.cli import main
    from optimizer.view.server import ViewerError, ViewerServer

    glb = _tiny_glb(tmp_path / "head.glb")
    three = _fake_three(tmp_path / "three")
    for host in ("0.0.0.0", "::", "192.168.1.2", "localhost"):
        with pytest.raises(ViewerError, match="127.0.0.1 only"):
            ViewerServer(glb, three, port=0, host=host)
    assert main(["view", str(glb), "--three", str(three), "--host", "0.0.0.0", "--no-open"]) == 2
    assert "127.0.0.1 only" in capsys.readouterr().err
    # a port in use is a usage error too, exit 2 like every other (issue 28 #10: it was 1)
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        assert (
            main(["view", str(glb), "--three", str(three), "--port", str(port), "--no-open"]) == 2
        )
    assert f"cannot listen on 127.0.0.1:{port}" in capsys.readouterr().err


def test_missing_three_is_an_error_naming_the_command(tmp_path, capsys, monkeypatch):
    from optimizer.cli import main
    from optimizer.view.server import ViewerError, resolve_three

    glb = _tiny_glb(tmp_path / "head.glb")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))  # the default place, empty
    monkeypatch.delenv("DIFFHEAD_THREE_DIR", raising=False)
    with pytest.raises(ViewerError, match=r"run `diffhead view --install-three`"):
        resolve_three()
    assert main(["view", str(glb), "--no-open"]) == 2
    err = capsys.readouterr().err
    assert (
        err.startswith("diffhead: error: three.js not found in")
        and "diffhead view --install-three" in err
    ), err
    assert main(["view", str(glb), "--three", str(tmp_path / "nowhere"), "--no-open"]) == 2
    assert "--three" in capsys.readouterr().err
    monkeypatch.setenv("DIFFHEAD_THREE_DIR", str(tmp_path / "elsewhere"))
    assert main(["view", str(glb), "--no-open"]) == 2
    assert "DIFFHEAD_THREE_DIR" in capsys.readouterr().err


def test_a_failed_install_of_three_says_what_npm_said(tmp_path):
    from optimizer.view.server import ViewerError, install_three

    with pytest.raises(
        ViewerError, match=r"npm install three@0\.0\.0-no-such-release into .* failed|npm is needed"
    ):
        install_three(tmp_path / "web", version="0.0.0-no-such-release")
    assert not (tmp_path / "web" / "node_modules" / "three").exists()


def test_a_bundle_without_bpy_is_an_error_saying_to_pass_a_glb(
    smoke_bundle, tmp_path, capsys, monkeypatch
):
    import importlib.util

    from optimizer.cli import main

    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "bpy" else real(name, *a)
    )
    assert (
        main(
            [
                "view",
                str(smoke_bundle),
                "--three",
                str(_fake_three(tmp_path / "three")),
                "--no-open",
            ]
        )
        == 2
    )
    err = capsys.readouterr().err
    assert "this Python has no bpy" in err and "pass a .glb" in err, err


def test_view_refuses_what_it_cannot_show(tmp_path, capsys):
    from optimizer.cli import main

    three = _fake_three(tmp_path / "three")
    (tmp_path / "not.glb").write_bytes(b"PK\x03\x04 not a glb")
    assert (
        main(["view", str(tmp_path / "not.glb"), "--three", str(three), "--no-open", "--port", "0"])
        == 2
    )
    assert "not a GLB" in capsys.readouterr().err
    assert main(["view", str(tmp_path / "missing.glb"), "--three", str(three), "--no-open"]) == 2
    assert "no such GLB" in capsys.readouterr().err
    glb = _tiny_glb(tmp_path / "head.glb")
    assert (
        main(
            [
                "view",
                str(glb),
                "--three",
                str(three),
                "--sequence",
                str(tmp_path / "none.npz"),
                "--no-open",
            ]
        )
        == 2
    )
    assert "no such sequence file" in capsys.readouterr().err
    assert main(["view", "--no-open"]) == 2
    assert "name a bundle folder or a .glb" in capsys.readouterr().err


def test_diffhead_view_serves_until_sigterm_or_ctrl_c_and_removes_its_export(tmp_path):
    """The command as a user runs it: it prints the URL, serves, and ends with exit 0 on SIGTERM
    or Ctrl-C (SIGINT)."""
    import signal
    import subprocess
    import sys
    import urllib.request

    from tests.blender_addon.helpers import ENV

    glb = _tiny_glb(tmp_path / "head.glb")
    three = _fake_three(tmp_path / "three")
    for sig in (signal.SIGTERM, signal.SIGINT):
        # SIGINT ignored, as a shell leaves it in a background job (CI launched with `&`): the
        # command sets its own handlers, so Ctrl-C's signal still stops it
        child = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "optimizer",
                "view",
                str(glb),
                "--three",
                str(three),
                "--port",
                "0",
                "--no-open",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=ENV,
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN),
        )
        try:
            line = child.stdout.readline()
            assert line.startswith(f"diffhead view: {glb} at http://127.0.0.1:"), (
                line + child.stderr.read()
            )
            url = line.split(" at ")[1].split()[0]
            with urllib.request.urlopen(url + "model.glb", timeout=10) as response:
                assert response.read() == glb.read_bytes()
            child.send_signal(sig)
            assert child.wait(20) == 0, child.stderr.read()
        finally:
            child.kill()
            child.wait()


def test_the_page_ships_in_the_package():
    import tomllib

    from optimizer.view.server import STATIC, STATIC_FILES

    config = tomllib.loads((STATIC.parents[2] / "pyproject.toml").read_text())["tool"]["setuptools"]
    shipped = config["package-data"]["optimizer.view"]
    assert all(
        any(Path(name).match(pattern) for pattern in shipped)
        for name in (f"static/{n}" for n in STATIC_FILES)
    )
    assert all((STATIC / name).is_file() for name in STATIC_FILES)
    assert not list(
        STATIC.rglob("three*.js")
    )  # three.js comes from npm, never a copy in the repository


def test_a_bundle_is_shown_from_its_up_to_date_glb_beside_it(tmp_path, exported, bundle):
    """`diffhead view BUNDLE` serves BUNDLE.glb when it is a straight export of that very bundle
    (its scene records the bundle's prompt, seed and creation time), without exporting again;
    a bundle made anew since, or a GLB of something else, is not taken."""
    import json
    import shutil
    import signal
    import subprocess
    import sys
    import urllib.request

    from optimizer.view.server import reusable_glb
    from tests.blender_addon.helpers import ENV

    copy = tmp_path / "zombie"
    shutil.copytree(bundle, copy)
    glb = tmp_path / "zombie.glb"
    shutil.copy(exported["static"], glb)
    assert reusable_glb(copy) == glb
    assert reusable_glb(tmp_path / "other") is None  # no bundle there
    child = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "optimizer",
            "view",
            str(copy),
            "--three",
            str(_fake_three(tmp_path / "three")),
            "--port",
            "0",
            "--no-open",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=ENV,
    )
    try:
        line = child.stdout.readline()
        assert line == f"diffhead view: {copy} as exported beside it, {glb}\n", line
        url = child.stdout.readline().split(" at ")[1].split()[0]
        with urllib.request.urlopen(url + "model.glb", timeout=10) as response:
            assert response.read() == glb.read_bytes()
        child.send_signal(signal.SIGINT)
        assert child.wait(20) == 0, child.stderr.read()
    finally:
        child.kill()
        child.wait()
    # the bundle written anew (another creation time): the GLB beside it is out of date
    meta = json.loads((copy / "avatar.json").read_text())
    meta["created"] = "2030-01-01T00:00:00Z"
    (copy / "avatar.json").write_text(json.dumps(meta))
    assert reusable_glb(copy) is None
    # a GLB without the record (exported from an edited scene, or by another tool): not taken
    shutil.copy(_tiny_glb(tmp_path / "tiny.glb"), glb)
    assert reusable_glb(copy) is None
