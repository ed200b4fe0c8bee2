"""Deployment export of SPIDER: ``python -m spider_jax.export`` writes a ``jax.export`` artefact
(:mod:`spider_jax.export.write`); :func:`load` runs it with nothing but jax and numpy
(:mod:`spider_jax.export.artifact`). Importing this package imports only the loader: no Flax, no model code.
"""

from spider_jax.export.artifact import OUTPUTS, ArtifactError, ExportedPass, check_compatible, load

__all__ = ["OUTPUTS", "ArtifactError", "ExportedPass", "check_compatible", "load"]
