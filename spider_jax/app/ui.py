"""The web page (gradio): a Match tab and a Calibrate tab over one :class:`~spider_jax.app.handlers.SpiderApp`.

:func:`serve` builds the page and serves it until interrupted. The server listens on ``127.0.0.1`` unless
told otherwise, never opens a public share link unless ``share=True``, sends no analytics and loads no
fonts or scripts from the internet (a theme of system fonts). Requests queue: the match and calibrate
events share one concurrency slot, so one request uses the model at a time. Uploads, gradio's cache and the
requests' files live under one temporary folder (``TMPDIR``), removed when the server stops (also on
SIGTERM); each request's own folder is removed when the request ends, and gradio's cache drops files
older than an hour.
"""

from __future__ import annotations

import atexit
import os
import shutil
import signal
import sys
import tempfile
import traceback

from spider_jax.app.handlers import CAMERA_MODELS, MATCHERS, PAIRS, AppError, SpiderApp, discard

CACHE_SECONDS = 3600  # gradio's delete_cache: every hour, files older than an hour
SYSTEM_FONTS = ["ui-sans-serif", "system-ui", "sans-serif"]
MONO_FONTS = ["ui-monospace", "monospace"]
INTRINSICS_HINT = "fx fy cx cy, f cx cy or the 9 entries of K (pixels; optional)"


def offline_environment(temp_root: str) -> None:
    """Settings read by gradio and huggingface_hub when they are imported: no analytics or version checks,
    no hub access, every temporary file under ``temp_root``."""
    os.environ["GRADIO_ANALYTICS_ENABLED"] = "False"
    os.environ["HF_HUB_OFFLINE"] = "1"
    os.environ["HF_HUB_DISABLE_TELEMETRY"] = "1"
    os.environ["GRADIO_TEMP_DIR"] = os.path.join(temp_root, "gradio")


def _internal_error(what: str) -> str:
    traceback.print_exc(file=sys.stderr)  # the server's log; the page gets one line
    return f"error: {what} failed unexpectedly ({sys.exc_info()[1].__class__.__name__}); see the server's log"


def _served(what: str, request, n_outputs: int) -> tuple:
    """``request()``'s outputs, or the status line of its refusal (then ``None`` for the other outputs)."""
    try:
        return request()
    except AppError as e:
        line = f"error: {e}"
    except Exception:
        line = _internal_error(what)
    return (line,) + (None,) * (n_outputs - 1)


def _on_match(app: SpiderApp):
    def request(*inputs):
        out = app.match(*inputs)
        return out.status, out.drawing, out.certainty_0to1, out.certainty_1to0, out.warp, out.pose

    def run(file0, file1, intrinsics0, intrinsics1):
        return _served("matching", lambda: request(file0, file1, intrinsics0, intrinsics1), 6)

    return run


class _Bar:
    """A calibration stage's bar (:class:`~spider_jax.sfm.pipeline.CalibrationOptions` ``progress``) on a
    ``gr.Progress``."""

    def __init__(self, progress, total: int, label: str):
        self.progress, self.total, self.label, self.done = progress, total, label, 0
        progress((0, total), desc=label)

    def update(self, n: int = 1) -> None:
        self.done += n
        self.progress((self.done, self.total), desc=self.label)


def _on_calibrate(app: SpiderApp, gr):
    def run(files, matcher, pairs, camera_model, progress=gr.Progress()):  # noqa: B008 (gradio's convention)
        progress(0, desc="checking the uploads")
        files = [getattr(f, "name", f) for f in files or []]

        def request():
            bars = lambda total, label: _Bar(progress, total, label)  # noqa: E731
            out = app.calibrate(files, matcher, pairs, camera_model, bars)
            return out.status, out.scene, out.preview, out.summary, out.model_zip, out.folder

        return _served("calibration", request, 6)

    return run


def build_page(app: SpiderApp, gr):
    """The ``gr.Blocks`` of the two tabs (``gr``: the gradio module)."""
    with gr.Blocks(title="SPIDER", analytics_enabled=False, delete_cache=(CACHE_SECONDS, CACHE_SECONDS)) as page:
        gr.Markdown("## SPIDER: two-view matching and camera calibration")
        with gr.Tab("Match", id="match"):
            _match_tab(app, gr)
        with gr.Tab("Calibrate", id="calibrate"):
            _calibrate_tab(app, gr)
    return page


def _match_tab(app: SpiderApp, gr) -> None:
    with gr.Row():
        file0 = gr.File(label="image 0", type="filepath", elem_id="match-image0")
        file1 = gr.File(label="image 1", type="filepath", elem_id="match-image1")
    with gr.Row():
        k0 = gr.Textbox(label="intrinsics of image 0", placeholder=INTRINSICS_HINT, elem_id="match-k0")
        k1 = gr.Textbox(label="intrinsics of image 1 (empty: those of image 0)", placeholder=INTRINSICS_HINT,
                        elem_id="match-k1")  # fmt: skip
    button = gr.Button("Match", variant="primary", elem_id="match-run")
    status = gr.Textbox(label="status", interactive=False, elem_id="match-status")
    drawing = gr.Image(label="matches (colour: confidence rank)", type="numpy", elem_id="match-drawing")
    with gr.Row():
        cert0 = gr.Image(label="certainty 0 -> 1 (blue 0, red 1)", type="numpy", elem_id="match-cert0")
        cert1 = gr.Image(label="certainty 1 -> 0", type="numpy", elem_id="match-cert1")
    warp = gr.Image(label="image 1 warped into image 0", type="numpy", elem_id="match-warp")
    pose = gr.JSON(label="relative pose (with intrinsics)", elem_id="match-pose")
    button.click(_on_match(app), [file0, file1, k0, k1], [status, drawing, cert0, cert1, warp, pose],
                 concurrency_id="model", concurrency_limit=1)  # fmt: skip


def _calibrate_tab(app: SpiderApp, gr) -> None:
    files = gr.File(label="images, or a zip of images (2 or more)", file_count="multiple", type="filepath",
                    elem_id="calib-files")  # fmt: skip
    with gr.Row():
        matcher = gr.Radio(list(MATCHERS), value="sift", label="matcher", elem_id="calib-matcher")
        pairs = gr.Dropdown(list(PAIRS), value=PAIRS[0], label="pairs", elem_id="calib-pairs")
        camera = gr.Dropdown(list(CAMERA_MODELS), value=CAMERA_MODELS[0], label="camera model", elem_id="calib-camera")
    button = gr.Button("Calibrate", variant="primary", elem_id="calib-run")
    status = gr.Textbox(label="status", interactive=False, elem_id="calib-status")
    scene = gr.Model3D(label="scene (points and cameras)", elem_id="calib-scene")
    preview = gr.Image(label="preview", type="filepath", elem_id="calib-preview")
    summary = gr.JSON(label="summary.json", elem_id="calib-summary")
    model = gr.File(label="COLMAP model (sparse/0, zip)", elem_id="calib-model")
    folder = gr.State(None)
    event = button.click(_on_calibrate(app, gr), [files, matcher, pairs, camera],
                         [status, scene, preview, summary, model, folder],
                         concurrency_id="model", concurrency_limit=1)  # fmt: skip
    event.then(discard, folder, None)  # the page holds copies now (gradio's cache)


def _remove_at_exit(temp_root: str) -> None:
    """``temp_root`` removed when the process exits, on SIGTERM too; COLMAP logs to stderr, not to files."""
    atexit.register(shutil.rmtree, temp_root, True)
    try:  # pycolmap's logging (glog) takes over SIGTERM when it is first imported: import it before, not later
        import pycolmap

        pycolmap.logging.logtostderr = True  # glog's default: log files in TMPDIR, never removed
    except ImportError:
        pass
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))  # SystemExit in the main thread: atexit runs


def serve(app: SpiderApp, temp_root: str, host: str = "127.0.0.1", port: int = 7860, share: bool = False) -> None:
    """Serve the page until interrupted; ``temp_root`` (the app's ``work_root`` lives in it) is removed at
    exit. ``share=True`` asks gradio for a public link (only when requested explicitly)."""
    _remove_at_exit(temp_root)
    import gradio as gr

    page = build_page(app, gr)
    page.queue(default_concurrency_limit=1)
    theme = gr.themes.Base(font=SYSTEM_FONTS, font_mono=MONO_FONTS)
    print(f"SPIDER app on http://{host}:{port} (temporary files in {temp_root})", flush=True)
    page.launch(server_name=host, server_port=port, share=bool(share), max_file_size=app.settings.max_bytes,
                allowed_paths=[app.settings.work_root], theme=theme, ssr_mode=False, show_error=False,
                inbrowser=False, quiet=True)  # fmt: skip


def make_temp_root() -> str:
    """A fresh temporary folder for one server (under ``TMPDIR``)."""
    return tempfile.mkdtemp(prefix="spider-app-")
