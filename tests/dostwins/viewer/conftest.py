"""The viewer's browser tests: one headless Chromium per module (Debian's ``chromium``, installed by
scripts/setup.sh, driven by Playwright's Python package; no ``playwright install``). A machine without it
fails these tests loudly rather than skipping them: a skip would hide a broken set-up."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from dexvla.data.imagesize import ImageSize

from ..helpers import wait_for

SIZE = ImageSize(height=48, width=64)
CHROMIUM_ARGS = ["--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--no-sandbox"]


@pytest.fixture(scope="module")
def browser():
    exe = shutil.which("chromium")
    if exe is None:
        pytest.fail("no `chromium` on PATH: the viewer's browser tests need Debian's chromium package "
                    "(scripts/setup.sh installs it)")
    from playwright.sync_api import sync_playwright

    pw = sync_playwright().start()
    b = pw.chromium.launch(executable_path=exe, args=CHROMIUM_ARGS)
    yield b
    b.close()
    pw.stop()


@pytest.fixture(scope="session")
def episode_dataset(tmp_path_factory) -> Path:
    """One pick_cube episode by the scripted expert, small views, the sim key on every line."""
    from dostwins.collect import CollectConfig, collect

    out = tmp_path_factory.mktemp("viewer") / "pick"
    rep = collect(CollectConfig(task="pick_cube", episodes=1, seed=1, image_size=SIZE), out, progress=False)
    assert rep.succeeded == 1, rep.failures
    return out


def connect(viewer, browser, tmp_path: Path | None = None, name: str = ""):  # noqa: ANN001, ANN201
    """A page on the viewer; waits until its client is connected and the GUI is drawn; with ``tmp_path``
    saves a screenshot there."""
    page = browser.new_page(viewport={"width": 640, "height": 480})
    page.goto(viewer.url)
    client = wait_for(lambda: next(iter(viewer.server.get_clients().values()), None), 30, "the browser to connect")
    page.get_by_text("dostwins view").first.wait_for(timeout=30_000)
    if tmp_path is not None:
        page.screenshot(path=str(tmp_path / f"{name}.png"))
    return page, client


def project(client, points: np.ndarray, h: int, w: int) -> np.ndarray:  # noqa: ANN001
    """Pixel (u, v) of world points in a render of ``client``'s camera (OpenCV axes, vertical fov)."""
    from dostwins.geometry import quat_to_mat

    R = quat_to_mat(np.asarray(client.camera.wxyz, np.float64))  # camera -> world
    p = (np.asarray(points) - np.asarray(client.camera.position)) @ R
    f = (h / 2) / np.tan(client.camera.fov / 2)
    return np.stack([f * p[:, 0] / p[:, 2] + w / 2, f * p[:, 1] / p[:, 2] + h / 2], axis=1)
