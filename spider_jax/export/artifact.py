"""Load and run an exported SPIDER pass with nothing but jax and numpy (no Flax, no spider_jax model code).

    from spider_jax.export import load
    f = load("export/micro_48x64")            # the folder `python -m spider_jax.export` wrote
    out = f(img0, img1)                        # uint8 [H, W, 3] (or [B, H, W, 3]) at the export size
    out["warp_0to1"], out["certainty_0to1"], out["desc0"], ...

An artefact folder holds three files:

* ``module.jax_export``: the serialized ``jax.export.Exported`` (StableHLO) of the both-orders 512 pass of
  ``SpiderMatcher`` for one input shape: ``f(weights, img0, img1)``, uint8 images in, normalised in the
  graph, the dense warps and certainties of both orders and the descriptors out (named as
  ``spider_jax.api.MatchResult``'s fields, :data:`OUTPUTS`). No weight is embedded in it.
* ``weights.npz``: the weights as a flat ``name -> array`` dict (uncompressed; bfloat16 arrays are stored as
  their uint16 bit patterns, the manifest names their dtype), passed as the first argument.
* ``manifest.json``: shapes, dtypes, the preprocessing, the output names, the platforms and the versions
  (jax, jaxlib, the ``jax.export`` calling convention and serialization versions) that wrote it.

Resizing is the caller's job: the images must already be ``H x W`` (the manifest's ``size``), as
``spider_jax.preprocess.resize_image_with_intrinsics`` makes them (long side to ``max(H, W)``, each side
floored to a multiple of 16, Pillow bicubic); :func:`load` refuses another shape or dtype, and an artefact
this jax cannot run, with an :class:`ArtifactError` that says why.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

FORMAT = "spider_jax.export/1"
MODULE_FILE, WEIGHTS_FILE, MANIFEST_FILE = "module.jax_export", "weights.npz", "manifest.json"
OUTPUTS = (
    "warp_0to1",
    "certainty_0to1",
    "warp_1to0",
    "certainty_1to0",
    "desc0",
    "desc1",
    "desc_conf0",
    "desc_conf1",
)
_BIT_VIEWS = {"bfloat16": np.uint16}  # dtypes .npz cannot hold, stored as their bit patterns


class ArtifactError(ValueError):
    """An artefact this jax cannot run, or inputs it was not exported for."""


def serialization_version() -> int | None:
    """The newest ``jax.export`` serialization schema this jax reads (a private constant: ``None`` if gone)."""
    try:
        from jax._src.export import serialization
    except ImportError:  # pragma: no cover - moved in a later jax
        return None
    return getattr(serialization, "_SERIALIZATION_VERSION", None)


def running_versions() -> dict:
    """The versions an artefact is checked against: this jax's."""
    return {
        "jax": jax.__version__,
        "jaxlib": _jaxlib_version(),
        "calling_convention": [
            jax.export.minimum_supported_calling_convention_version,
            jax.export.maximum_supported_calling_convention_version,
        ],
        "serialization": serialization_version(),
    }


def _jaxlib_version() -> str | None:
    try:
        from jaxlib import version

        return version.__version__
    except (ImportError, AttributeError):  # pragma: no cover
        return None


def _version_tuple(text: str) -> tuple[int, ...]:
    return tuple(int(p) for p in re.findall(r"\d+", text.split("+")[0])[:3])


def check_compatible(manifest: dict, *, platform: str | None = None, allow_newer_jax: bool = False) -> None:
    """Raise :class:`ArtifactError` unless this jax can run the artefact of ``manifest`` on ``platform``
    (default: ``jax.export.default_export_platform()``, the platform of the default backend).

    Refused: another format; a calling convention outside this jax's supported range; a serialization
    schema newer than this jax reads; an artefact written by a newer jax than this one (``jax.export``
    promises backward compatibility, an old jax reading a newer artefact is not; ``allow_newer_jax``
    overrides this one check); a platform the artefact was not lowered for.
    """
    if manifest.get("format") != FORMAT:
        raise ArtifactError(f"not a {FORMAT} artefact (manifest format {manifest.get('format')!r})")
    wrote, here = manifest.get("versions", {}), running_versions()
    cc, (lo, hi) = wrote.get("calling_convention"), here["calling_convention"]
    if not isinstance(cc, int) or not lo <= cc <= hi:
        raise ArtifactError(
            f"incompatible jax: the artefact uses jax.export calling convention version {cc} (written by jax "
            f"{wrote.get('jax')}); jax {here['jax']} runs versions {lo}..{hi}. Re-export it with this jax."
        )
    ser, ser_here = wrote.get("serialization"), here["serialization"]
    if ser_here is not None and (not isinstance(ser, int) or ser > ser_here):
        raise ArtifactError(
            f"incompatible jax: the artefact's jax.export serialization version is {ser} (written by jax "
            f"{wrote.get('jax')}); jax {here['jax']} reads versions up to {ser_here}. Re-export it with this jax."
        )
    writer = str(wrote.get("jax", ""))
    if not allow_newer_jax and (not writer or _version_tuple(writer) > _version_tuple(here["jax"])):
        raise ArtifactError(
            f"incompatible jax: the artefact was written by jax {writer or '(unknown)'}, newer than this jax "
            f"{here['jax']} (jax.export is backward compatible only). Upgrade jax, re-export with this one, or "
            "pass allow_newer_jax=True to try anyway."
        )
    platform = platform or jax.export.default_export_platform()
    if platform not in manifest.get("platforms", ()):
        raise ArtifactError(
            f"the artefact was lowered for {manifest.get('platforms')}, not for this platform {platform!r}; "
            f"re-export with --platforms {platform}"
        )


def _read_weights(path: Path, manifest: dict) -> dict[str, np.ndarray]:
    table = manifest["weights"]["arrays"]
    with np.load(path, allow_pickle=False) as npz:
        if set(npz.files) != set(table):
            missing, extra = sorted(set(table) - set(npz.files)), sorted(set(npz.files) - set(table))
            raise ArtifactError(f"{path} does not match the manifest: missing {missing[:5]}, extra {extra[:5]}")
        out = {}
        for name, spec in table.items():
            arr = npz[name]
            if spec["dtype"] in _BIT_VIEWS:
                arr = arr.view(jnp.dtype(spec["dtype"]))
            if list(arr.shape) != spec["shape"] or str(arr.dtype) != spec["dtype"]:
                raise ArtifactError(f"weight {name}: {arr.dtype}{list(arr.shape)}, manifest {spec}")
            out[name] = arr
    return out


class ExportedPass:
    """``f(img0, img1)`` of an artefact (:func:`load`): uint8 ``[H, W, 3]`` or ``[B, H, W, 3]`` RGB images
    at the export size in, a dict of :data:`OUTPUTS` (jax arrays; no batch axis for unbatched inputs) out.

    Attributes: ``manifest`` (the dict), ``size`` ``(H, W)``, ``batch``, ``platforms``, ``exported`` (the
    ``jax.export.Exported``), ``weights`` (the ``name -> jax.Array`` dict on the device).
    """

    def __init__(self, manifest: dict, exported: jax.export.Exported, weights: dict):
        self.manifest, self.exported, self.weights = manifest, exported, weights
        self.size, self.batch = tuple(manifest["size"]), int(manifest["batch"])
        self.platforms = tuple(manifest["platforms"])
        self._call = jax.jit(exported.call)

    def _check(self, name: str, img):
        img = img if hasattr(img, "shape") and hasattr(img, "dtype") else np.asarray(img)
        h, w = self.size
        if np.dtype(img.dtype) != np.uint8:
            raise ArtifactError(f"{name} must be uint8 RGB (the artefact normalises it), got dtype {img.dtype}")
        batched = tuple(img.shape) == (self.batch, h, w, 3)
        if not batched and not (tuple(img.shape) == (h, w, 3) and self.batch == 1):
            want = f"[{h}, {w}, 3]" + (" or " if self.batch == 1 else " batched as ") + f"[{self.batch}, {h}, {w}, 3]"
            raise ArtifactError(
                f"{name} has shape {list(img.shape)}; this artefact was exported for {want} "
                f"(resize to {h}x{w} first, see the manifest's 'preprocessing', or export another --size/--batch)"
            )
        return (img if batched else img[None]), batched

    def __call__(self, img0, img1) -> dict:
        (x0, b0), (x1, b1) = self._check("img0", img0), self._check("img1", img1)
        out = self._call(self.weights, x0, x1)
        return out if b0 and b1 else {k: v[0] for k, v in out.items()}


def load(path, *, platform: str | None = None, allow_newer_jax: bool = False) -> ExportedPass:
    """Read the artefact folder ``path`` (module, weights, manifest) and return its :class:`ExportedPass`.

    Args:
      platform: where it will run (default: the default backend's); checked against the manifest.
      allow_newer_jax: try an artefact written by a newer jax (see :func:`check_compatible`).

    Raises:
      ArtifactError: the artefact is incomplete or cannot run on this jax / platform.
    """
    path = Path(path)
    for name in (MANIFEST_FILE, MODULE_FILE, WEIGHTS_FILE):
        if not (path / name).is_file():
            raise ArtifactError(f"{path} is not a complete artefact: {name} is missing")
    manifest = json.loads((path / MANIFEST_FILE).read_text())
    check_compatible(manifest, platform=platform, allow_newer_jax=allow_newer_jax)
    try:
        exported = jax.export.deserialize(bytearray((path / MODULE_FILE).read_bytes()))
    except Exception as err:  # a flatbuffer from another schema fails deep inside: say what it was
        raise ArtifactError(f"cannot deserialize {path / MODULE_FILE} with jax {jax.__version__}: {err!r}") from err
    cc = exported.calling_convention_version
    if cc != manifest["versions"]["calling_convention"]:
        raise ArtifactError(f"{path}: the module's calling convention {cc} differs from the manifest's")
    weights = jax.device_put(_read_weights(path / WEIGHTS_FILE, manifest))
    return ExportedPass(manifest, exported, weights)
