"""The web app (``spider-app``, ``python -m spider_jax.app``): a page with a Match tab (two images, optional
intrinsics: the drawn matches, both certainty maps, the warp and the relative pose) and a Calibrate tab
(several images or a zip: the 3D scene, the preview, the summary and the COLMAP model), over one SPIDER
model loaded once. :mod:`.handlers` serves the requests (no web page needed: the tests call it directly),
:mod:`.uploads` checks the uploads, :mod:`.ui` is the gradio page (the optional ``[app]`` extra). docs/APP.md.
"""
