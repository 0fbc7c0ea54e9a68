"""The README's own install, used as a user uses it: a virtual environment made exactly as the
Quick start makes it (``pip install torch==2.13.0`` then ``pip install -e ".[blender]"``, no
``[dev]``), in which the demo, ``evaluate`` with the landmark detector present, ``export`` and
``view`` run. The tests themselves run in the dev environment; every command here runs in the
user's. A dependency that only ``[dev]`` brings (as ``rtree`` once was, which ``evaluate``'s
landmark step needs through ``trimesh.proximity``) fails here.

``.ci/run`` builds that environment in ``.venv/user`` and names it in ``$DIFFHEAD_USER_VENV``;
without it these tests skip, saying how to run them.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import urllib.parse
import urllib.request
from pathlib import Path

import pytest

from tests.view.conftest import three_dir  # noqa: F401 - the fixture, shared

USER_VENV = os.environ.get("DIFFHEAD_USER_VENV") and str(
    Path(os.environ["DIFFHEAD_USER_VENV"]).resolve()
)

pytestmark = pytest.mark.skipif(
    not USER_VENV,
    reason="no user environment: set DIFFHEAD_USER_VENV to a venv made as the README's Quick start "
    'makes it (python3 -m venv V && V/bin/pip install torch==2.13.0 && V/bin/pip install -e ".[blender]"; '
    ".ci/run builds .venv/user)",
)


def _venv_bin(name: str) -> str:
    return str(Path(USER_VENV) / "bin" / name)


def _run(args: list[str], cwd: Path, timeout: float, **env) -> subprocess.CompletedProcess:
    done = subprocess.run(
        [_venv_bin("diffhead"), *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, **env},
    )
    assert done.returncode == 0, (
        f"diffhead {' '.join(args)}: exit {done.returncode}\n{done.stderr[-3000:]}"
    )
    return done


@pytest.fixture(scope="module")
def demo_out(tmp_path_factory) -> Path:
    """The Quick start's first command, in the user's environment."""
    work = tmp_path_factory.mktemp("user")
    _run(["demo", "demo-out"], work, timeout=1800)
    return work / "demo-out"


def test_the_user_environment_has_no_dev_extras():
    for module in ("pytest", "smplx", "playwright"):
        found = subprocess.run(
            [_venv_bin("python"), "-c", f"import {module}"], capture_output=True, text=True
        )
        assert found.returncode != 0, (
            f"{module} is installed in {USER_VENV}: not the README's user venv"
        )


def test_the_demo_writes_what_it_promises(demo_out):
    bundle = demo_out / "blue_hat"
    for name in ("avatar.json", "avatar.npz", "texture.png", "previews/final.png"):
        assert (bundle / name).is_file(), name


def test_evaluate_with_the_detector_present(demo_out, tmp_path):
    from optimizer.landmarks.detector import DetectorError, FaceMeshDetector

    try:
        FaceMeshDetector().close()
    except DetectorError as exc:
        pytest.skip(f"the landmark detector is not installed here (.ci/run installs it): {exc}")
    report = tmp_path / "report.json"
    done = _run(
        [
            "evaluate",
            str(demo_out / "blue_hat"),
            "--renders",
            "4",
            "--size",
            "128",
            "--json",
            str(report),
        ],
        tmp_path,
        timeout=900,
    )
    assert "with the CLIP the bundles record" in done.stderr  # no --clip: the world's own
    result = json.loads(report.read_text())
    assert result["failures"] == []
    alignment = result["rows"][0]["landmark_alignment"]
    # the landmark step ran to its end (a face found, or why not), not failed on an import
    assert "renders" in alignment or alignment["px"] is not None, alignment


@pytest.mark.parametrize("name", ["user.glb", "user.fbx"])
def test_export(demo_out, tmp_path, name):
    _run(
        ["export", str(demo_out / "blue_hat"), "--out", str(tmp_path / name)], tmp_path, timeout=600
    )
    assert (tmp_path / name).stat().st_size > 10_000


def test_view_serves_the_page(demo_out, tmp_path, three_dir):  # noqa: F811 - the fixture
    viewer = subprocess.Popen(
        [_venv_bin("diffhead"), "view", str(demo_out / "blue_hat"), "--no-open", "--port", "0"],
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env={**os.environ, "DIFFHEAD_THREE_DIR": str(three_dir)},
    )
    try:
        url, seen = None, []
        for line in viewer.stdout:
            seen.append(line)
            if " at http://" in line:
                url = line.split(" at ", 1)[1].split()[0]
                break
        assert url, "".join(seen)
        page = urllib.request.urlopen(url, timeout=30).read().decode()
        config = json.loads(
            urllib.request.urlopen(urllib.parse.urljoin(url, "config.json"), timeout=30).read()
        )
        assert "<html" in page.lower() and config["name"]
    finally:
        viewer.send_signal(signal.SIGINT)
        try:
            viewer.wait(timeout=60)
        except subprocess.TimeoutExpired:
            viewer.kill()
    assert viewer.returncode in (0, -signal.SIGINT, 130), viewer.returncode
