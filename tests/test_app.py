"""The web app (``spider-app``, :mod:`spider_jax.app`): its request handlers without a browser (bad uploads get
their message, temporary folders go), then the page itself in headless Chromium (Debian's ``chromium`` and
``chromium-driver``, driven with Selenium): one app process (micro model, random weights) serves every browser
check; the Match tab draws matches and both certainty maps, the Calibrate tab (SIFT, 7 synthetic views) gives a
scene, a preview, a summary and a COLMAP model zip, bad uploads show their message, the page fetches nothing
from another host, and the app's temporary folder is gone once it stops. A screenshot of each tab goes to
``$SPIDER_TEST_ARTIFACTS`` (default: a folder under pytest's tmp dir; the paths are printed)."""

from __future__ import annotations

import io
import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
import zipfile
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from spider_jax.app.handlers import AppSettings, SpiderApp, discard, parse_intrinsics
from spider_jax.app.uploads import AppError, UploadError, collect_images, decode_image

ROOT = Path(__file__).resolve().parents[1]


def _png(path, h=64, w=80, seed=0) -> str:
    Image.fromarray(np.random.default_rng(seed).integers(0, 255, (h, w, 3), np.uint8)).save(path)
    return str(path)


def _truncated_jpeg(path) -> str:
    buf = io.BytesIO()
    Image.fromarray(np.random.default_rng(1).integers(0, 255, (120, 160, 3), np.uint8)).save(buf, "JPEG")
    Path(path).write_bytes(buf.getvalue()[: len(buf.getvalue()) // 2])
    return str(path)


def _bad_files(tmp_path) -> dict:
    """name -> (path, the calibrate tab's message, the match tab's message as image 1)"""
    (tmp_path / "notes.txt").write_text("not an image")
    (tmp_path / "fake.jpg").write_text("not an image either")
    return {
        "text file": (str(tmp_path / "notes.txt"), "notes.txt: not an image file name", "image 1 is not an image"),
        "text named .jpg": (str(tmp_path / "fake.jpg"), "fake.jpg is not an image", "image 1 is not an image"),
        "truncated JPEG": (_truncated_jpeg(tmp_path / "cut.jpg"), "cut.jpg is damaged or truncated",
                           "image 1 is damaged or truncated"),
    }  # fmt: skip


@pytest.fixture
def sift_app(tmp_path):
    """An app without a SPIDER model (SIFT calibration only), 1 MiB upload limit."""
    return SpiderApp(None, AppSettings(work_root=str(tmp_path / "work"), max_upload_mb=1, max_images=8))


# ---------------------------------------------------------------------------------------------- handlers
def test_bad_uploads_get_their_message(tmp_path, sift_app):
    good = [_png(tmp_path / f"ok{i}.png", seed=i) for i in range(2)]
    for path, message, as_image1 in _bad_files(tmp_path).values():
        with pytest.raises(UploadError, match=message):
            sift_app.calibrate([good[0], path])
        with pytest.raises(UploadError, match=as_image1):
            decode_image(path, "image 1")
    with pytest.raises(UploadError, match="at least 2 images; got 1"):
        sift_app.calibrate(good[:1])
    big = tmp_path / "big.png"
    big.write_bytes(os.urandom(2**20 + 1))
    with pytest.raises(UploadError, match=r"1\.0 MB; the limit is 1 MB \(--max-upload-mb\)"):
        sift_app.calibrate([good[0], str(big)])
    (tmp_path / "broken.zip").write_bytes(b"PK\x03\x04 no archive")
    with pytest.raises(UploadError, match="broken.zip is not a readable zip archive"):
        sift_app.calibrate([str(tmp_path / "broken.zip")])
    with pytest.raises(AppError, match="unknown matcher 'orb'"):
        sift_app.calibrate(good, matcher="orb")
    with pytest.raises(AppError, match="no SPIDER model is loaded"):
        sift_app.calibrate(good, matcher="spider")
    with pytest.raises(AppError, match="upload two images"):
        sift_app.match(good[0], None)
    assert os.listdir(tmp_path / "work") == []  # every request's folder is gone, failed ones too


def test_match_checks_uploads_before_the_model(tmp_path):
    class NoModel:  # any use of the model fails the test
        def __getattr__(self, name):
            raise AssertionError(f"the model was used ({name}) for a bad upload")

    app = SpiderApp(NoModel(), AppSettings(work_root=str(tmp_path / "work"), max_upload_mb=1))
    good = _png(tmp_path / "ok.png")
    for path, _, as_image1 in _bad_files(tmp_path).values():
        with pytest.raises(UploadError, match=as_image1):
            app.match(good, path)
    with pytest.raises(AppError, match="intrinsics of image 0: 'a b c d' are not numbers"):
        app.match(good, good, "a b c d")
    with pytest.raises(AppError, match="intrinsics of image 1: give fx fy cx cy"):
        app.match(good, good, "100 100 40 32", "1 2")
    with pytest.raises(AppError, match="give the intrinsics of image 0 too"):
        app.match(good, good, "", "100 100 40 32")


def test_intrinsics_forms():
    K = np.array([[100.0, 0, 40], [0, 90, 32], [0, 0, 1]])
    assert np.array_equal(parse_intrinsics("100 90 40 32", "a"), K)
    assert np.array_equal(parse_intrinsics("100, 0, 40, 0, 90, 32, 0, 0, 1", "a"), K)
    assert np.array_equal(parse_intrinsics("100 40 32", "a")[1, 1], 100.0)
    assert parse_intrinsics("  ", "a") is None
    with pytest.raises(AppError, match="focal lengths must be positive"):
        parse_intrinsics("-1 90 40 32", "a")


def test_zip_members_land_under_plain_names(tmp_path):
    archive = tmp_path / "views.zip"
    with zipfile.ZipFile(archive, "w") as z:
        z.write(_png(tmp_path / "a.png"), "../../escape.png")
        z.write(_png(tmp_path / "b.png", seed=1), "sub/a.png")
        z.write(_png(tmp_path / "c.png", seed=2), "other/a.png")
        z.writestr("readme.txt", "skipped")
    dest = tmp_path / "dest"
    paths = collect_images([archive], str(dest), 2**20)
    assert sorted(os.path.basename(p) for p in paths) == ["a.png", "a_1.png", "escape.png"]
    assert sorted(os.listdir(dest)) == ["a.png", "a_1.png", "escape.png"] and not (tmp_path / "escape.png").exists()


def test_sift_calibration_handler(tmp_path, sift_app):
    """A zip of 6 synthetic views: the scene, the preview, the summary and the model zip, with progress bars;
    the request's working folder is gone, the results folder stays until it is discarded."""
    from spider_jax.testing.scenes import make_multiview_scene, write_scene

    views = write_scene(make_multiview_scene(6, H=192, W=256, seed=0), tmp_path / "views")
    with zipfile.ZipFile(tmp_path / "views.zip", "w") as z:
        for p in views:
            z.write(p, os.path.basename(p))
    bars = []

    class Bar:
        def __init__(self, total, label):
            bars.append([label, total, 0])

        def update(self, n=1):
            bars[-1][2] += n

    app = SpiderApp(None, AppSettings(work_root=sift_app.settings.work_root, max_upload_mb=20))
    out = app.calibrate([str(tmp_path / "views.zip")], "sift", "exhaustive", "PINHOLE", Bar)
    assert out.summary["n_images"] == 6 and out.summary["registered"] >= 4, out.summary
    assert out.status.startswith(f"registered {out.summary['registered']} of 6 images")
    assert ["match", 15, 15] in bars, bars
    with zipfile.ZipFile(out.model_zip) as z:
        assert {"sparse/0/cameras.bin", "sparse/0/images.bin", "sparse/0/points3D.bin"} <= set(z.namelist())
    assert Image.open(out.preview).size[0] > 0 and os.path.getsize(out.scene) > 0
    assert os.listdir(app.settings.work_root) == [os.path.basename(out.folder)]
    discard(out.folder)
    assert os.listdir(app.settings.work_root) == []


def test_spider_calibration_handler_uses_the_loaded_model(tmp_path, scene12):
    """The SPIDER matcher of the Calibrate tab is the app's one model (micro, random weights, 64 px pass):
    random weights match nothing consistently, so the request ends in the pipeline's message, and its
    folders are gone."""
    from spider_jax.api import SpiderMatcher
    from spider_jax.config import config_from_name

    s, root = scene12
    model = SpiderMatcher.from_config(config_from_name("micro"), coarse_size=64)
    app = SpiderApp(model, AppSettings(work_root=str(tmp_path / "work"), num_matches=300))
    views = [str(root / "images" / name) for name in s.names[:3]]
    with pytest.raises(AppError, match="calibration failed: .*(verification|mapper|only [0-2] of 3 images registered)"):
        app.calibrate(views, "spider", "exhaustive", "PINHOLE")
    assert os.listdir(tmp_path / "work") == []


def test_page_queues_model_requests_and_sends_no_analytics(tmp_path):
    """Both tabs' requests share one concurrency slot (one at a time on the model, the rest queue); no
    analytics; gradio's cache is swept."""
    gr = pytest.importorskip("gradio", reason="the web app needs gradio (pip install -e '.[app]')")
    from spider_jax.app.ui import CACHE_SECONDS, build_page

    page = build_page(SpiderApp(None, AppSettings(work_root=str(tmp_path))), gr)
    runs = [f for f in page.fns.values() if f.name == "run"]
    assert len(runs) == 2 and all(f.concurrency_id == "model" and f.concurrency_limit == 1 for f in runs)
    assert page.analytics_enabled is False and page.delete_cache == (CACHE_SECONDS, CACHE_SECONDS)


# ---------------------------------------------------------------------------------------------- the page
BROWSER_ARGS = ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--disable-gpu",
                "--enable-unsafe-swiftshader", "--window-size=1280,1900")  # fmt: skip
START_TIMEOUT, MATCH_TIMEOUT, CALIBRATE_TIMEOUT = 180, 420, 240
DRIVER_TIMEOUT = 600  # one chromedriver command (selenium's default, 120 s, ran out on a host at load 19)


def _needs_browser():
    pytest.importorskip("gradio", reason="the web app needs gradio (pip install -e '.[app]')")
    pytest.importorskip("selenium", reason="the browser test needs selenium (pip install -e '.[dev]')")
    for exe, package in (("chromium", "chromium"), ("chromedriver", "chromium-driver")):
        if not shutil.which(exe):
            pytest.skip(f"no {exe} on PATH: the browser test needs Debian's {package} (apt-get install {package})")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Server:
    """``python -m spider_jax.app`` on a free port of 127.0.0.1, its temporary files under ``tmp``."""

    def __init__(self, tmp: Path):
        self.tmp, self.port = tmp, _free_port()
        self.url = f"http://127.0.0.1:{self.port}/"
        self.log = open(tmp.parent / "app.log", "w")  # noqa: SIM115 (closed in stop)
        # At XLA's least effort (as the GPU script's dry run): the page's plumbing is checked here, not numbers,
        # and the micro model's passes compile in about half the time.
        env = {**os.environ, "PYTHONPATH": str(ROOT), "TMPDIR": str(tmp), "JAX_PLATFORMS": "cpu",
               "JAX_DISABLE_MOST_OPTIMIZATIONS": "1"}  # fmt: skip
        argv = [sys.executable, "-m", "spider_jax.app", "--random-weights", "--config", "micro",
                "--port", str(self.port), "--max-upload-mb", "4", "--num-matches", "2000"]  # fmt: skip
        self.proc = subprocess.Popen(argv, cwd=ROOT, env=env, stdout=self.log, stderr=subprocess.STDOUT)

    def wait_ready(self) -> None:
        deadline = time.monotonic() + START_TIMEOUT
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                pytest.fail(f"the app exited ({self.proc.returncode}):\n{self.output()}")
            try:
                with urllib.request.urlopen(self.url, timeout=5) as r:
                    if r.status == 200:
                        return
            except OSError:
                time.sleep(0.5)
        pytest.fail(f"the app did not answer within {START_TIMEOUT} s:\n{self.output()}")

    def output(self) -> str:
        self.log.flush()
        return (self.tmp.parent / "app.log").read_text()[-4000:]

    def stop(self) -> int | None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.log.close()
        return self.proc.returncode


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    _needs_browser()
    tmp = tmp_path_factory.mktemp("app") / "tmp"
    tmp.mkdir()
    srv = _Server(tmp)
    try:
        srv.wait_ready()
        yield srv
    finally:
        srv.stop()


@pytest.fixture(scope="module")
def browser(server):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    for arg in BROWSER_ARGS:
        options.add_argument(arg)
    options.binary_location = shutil.which("chromium")
    driver = webdriver.Chrome(service=Service(shutil.which("chromedriver")), options=options)
    driver.command_executor.client_config.timeout = DRIVER_TIMEOUT
    driver.set_page_load_timeout(DRIVER_TIMEOUT)
    yield driver
    driver.quit()


@pytest.fixture(scope="module")
def artifacts(tmp_path_factory) -> Path:
    path = Path(os.environ.get("SPIDER_TEST_ARTIFACTS") or tmp_path_factory.mktemp("app_artifacts"))
    path.mkdir(parents=True, exist_ok=True)
    return path


def _screenshot(driver, artifacts: Path, name: str) -> None:
    path = artifacts / name
    driver.save_screenshot(str(path))
    print(f"screenshot: {path}")


def _css(driver, selector):
    from selenium.webdriver.common.by import By

    return driver.find_elements(By.CSS_SELECTOR, selector)


def _wait(driver, condition, timeout: float, what: str):
    from selenium.common.exceptions import TimeoutException
    from selenium.webdriver.support.ui import WebDriverWait

    try:
        return WebDriverWait(driver, timeout, poll_frequency=1.0).until(lambda d: condition())
    except TimeoutException:
        pytest.fail(f"{what}: nothing within {timeout} s")


def _open(driver, server, tab: str) -> None:
    driver.get(server.url)
    _wait(driver, lambda: _css(driver, "button[role=tab]"), 60, "the page's tabs")
    if tab != "Match":
        next(t for t in _css(driver, "button[role=tab]") if t.text == tab).click()
    first = {"Match": "#match-image0", "Calibrate": "#calib-files"}[tab]
    _wait(driver, lambda: _css(driver, f"{first} input[type=file]"), 30, f"the {tab} tab's upload")


def _upload(driver, elem_id: str, *paths) -> None:
    _css(driver, f"#{elem_id} input[type=file]")[0].send_keys("\n".join(str(p) for p in paths))
    names = [Path(p).name for p in paths]

    def listed():  # the component lists each file (stem and extension in separate elements)
        text = "".join(_css(driver, f"#{elem_id}")[0].get_attribute("textContent").split())
        return all(n in text for n in names)

    _wait(driver, listed, 30, f"{elem_id}'s upload")


def _status(driver, elem_id: str) -> str:
    boxes = _css(driver, f"#{elem_id} textarea")
    return boxes[0].get_attribute("value") if boxes else ""


def _run(driver, button: str, status: str, timeout: float) -> str:
    _css(driver, f"#{button}")[0].click()
    return _wait(driver, lambda: _status(driver, status), timeout, f"{status} after {button}")


def _loaded_images(driver, elem_id: str) -> list[tuple[int, int]]:
    """(naturalWidth, naturalHeight) of the loaded ``<img>`` elements inside ``#elem_id`` with a non-empty src."""
    script = "const i = arguments[0]; return i.complete && i.src ? [i.naturalWidth, i.naturalHeight] : null"
    return [tuple(s) for im in _css(driver, f"#{elem_id} img") if (s := driver.execute_script(script, im))]


def _foreign_requests(driver, server) -> list[str]:
    names = driver.execute_script("return performance.getEntriesByType('resource').map(e => e.name)")
    return [n for n in names if not n.startswith(server.url.rstrip("/")) and not n.startswith(("data:", "blob:"))]


def test_match_tab(server, browser, artifacts, tmp_path):
    from spider_jax.data.synthetic import make_pair

    pair = make_pair(0, H=192, W=256)
    paths = [tmp_path / "a.png", tmp_path / "b.png"]
    for path, image in zip(paths, (pair["image0"], pair["image1"])):
        Image.fromarray(image).save(path)
    K = pair["K0"]
    _open(browser, server, "Match")
    _upload(browser, "match-image0", paths[0])
    _upload(browser, "match-image1", paths[1])
    _css(browser, "#match-k0 textarea")[0].send_keys(f"{K[0, 0]} {K[1, 1]} {K[0, 2]} {K[1, 2]}")
    status = _run(browser, "match-run", "match-status", MATCH_TIMEOUT)
    assert "matches (" in status and "relative pose:" in status, status
    for elem_id in ("match-drawing", "match-cert0", "match-cert1", "match-warp"):
        _wait(browser, lambda e=elem_id: _loaded_images(browser, e), 30, f"{elem_id}'s picture")
        (w, h), *_ = _loaded_images(browser, elem_id)
        assert w > 0 and h > 0, elem_id
    assert _loaded_images(browser, "match-drawing")[0][0] == 512  # both 256-wide images side by side
    assert '"inliers"' in _css(browser, "#match-pose")[0].text.replace("\n", "")
    assert not _foreign_requests(browser, server)  # offline: no font, script or analytics from elsewhere
    _screenshot(browser, artifacts, "app_match.png")


def test_bad_uploads_show_their_message(server, browser, artifacts, tmp_path):
    good = _png(tmp_path / "ok.png", 96, 128)
    for label, (path, _, as_image1) in _bad_files(tmp_path).items():
        _open(browser, server, "Match")
        _upload(browser, "match-image0", good)
        _upload(browser, "match-image1", path)
        status = _run(browser, "match-run", "match-status", 60)
        assert status.startswith(f"error: {as_image1}") and "Traceback" not in status, (label, status)
    _screenshot(browser, artifacts, "app_match_error.png")
    _open(browser, server, "Match")
    big = tmp_path / "big.png"
    big.write_bytes(os.urandom(5 * 2**20))  # the server's --max-upload-mb is 4
    _css(browser, "#match-image0 input[type=file]")[0].send_keys(str(big))
    body = lambda: _css(browser, "body")[0].text  # noqa: E731
    _wait(browser, lambda: "exceed the maximum allowed size of 4.0 Mb" in body(), 30, "the size limit's message")
    _open(browser, server, "Calibrate")
    _upload(browser, "calib-files", good)
    status = _run(browser, "calib-run", "calib-status", 60)
    assert status == "error: calibration needs at least 2 images; got 1", status


def test_calibrate_tab(server, browser, artifacts, tmp_path):
    from spider_jax.testing.scenes import make_multiview_scene, write_scene

    views = write_scene(make_multiview_scene(7, H=192, W=256, seed=0), tmp_path / "views")
    _open(browser, server, "Calibrate")
    _upload(browser, "calib-files", *views)
    status = _run(browser, "calib-run", "calib-status", CALIBRATE_TIMEOUT)
    assert status.startswith("registered ") and " of 7 images" in status, status
    assert int(status.split()[1]) >= 5, status
    _wait(browser, lambda: _css(browser, "#calib-scene canvas"), 30, "the 3D scene's canvas")
    _wait(browser, lambda: _loaded_images(browser, "calib-preview"), 30, "the preview")
    assert '"registered"' in _css(browser, "#calib-summary")[0].text.replace("\n", "")
    links = [a.get_attribute("href") for a in _css(browser, "#calib-model a") if a.get_attribute("href")]
    assert links and links[0].endswith("colmap_model.zip"), links
    with urllib.request.urlopen(links[0], timeout=30) as r:
        names = zipfile.ZipFile(io.BytesIO(r.read())).namelist()
    assert "sparse/0/points3D.bin" in names, names
    _screenshot(browser, artifacts, "app_calibrate.png")
    requests = server.tmp / next(iter(os.listdir(server.tmp))) / "requests"
    _wait(browser, lambda: os.listdir(requests) == [], 30, "the requests' folders removed")


def test_temporary_files_are_removed_at_exit(server, browser):
    roots = [p for p in os.listdir(server.tmp) if p.startswith("spider-app-")]
    assert len(roots) == 1, roots
    browser.get("about:blank")  # the page's open connections would hold up the server's shutdown
    assert server.stop() == 0, server.output()
    assert not os.listdir(server.tmp), os.listdir(server.tmp)
