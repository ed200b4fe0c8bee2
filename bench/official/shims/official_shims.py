"""Import-time shims needed to run the official SPIDER inference on a CPU-only torch.

None of these touch any code that the symmetric inference executes; see README.md.
"""

import os
import sys
import types

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(os.path.dirname(os.path.dirname(HERE)))  # bench/official/shims -> the repo root
# Where bench/official/setup.sh extracted the official sources: ${OFFICIAL_SRC:-$DEST/src}, DEST
# defaulting to <repo>/.cache/official_bench (git-ignored).
DEST = os.environ.get("DEST") or os.path.join(REPO, ".cache", "official_bench")
OFFICIAL_SRC = os.path.abspath(os.environ.get("OFFICIAL_SRC") or os.path.join(DEST, "src"))
SPIDER_SRC = os.path.join(OFFICIAL_SRC, "spider")  # Zhimin00/spider @ 504bd3c (vendors dust3r + croco)
MAST3R_SRC = os.path.join(OFFICIAL_SRC, "mast3r")  # naver/mast3r @ f5209af (dust3r -> ../spider/dust3r)
if not (os.path.isdir(os.path.join(SPIDER_SRC, "spider")) and os.path.isdir(os.path.join(MAST3R_SRC, "mast3r"))):
    raise SystemExit(
        f"official sources not found under {OFFICIAL_SRC} (expected spider/ and mast3r/): run "
        "bench/official/setup.sh first, or set OFFICIAL_SRC (or DEST) to where it extracted them"
    )

# 1. torchvision (CUDA-linked ops) next to torch+cpu: see tv_cpu_shim.py.
sys.path.insert(0, HERE)
import tv_cpu_shim  # noqa: E402,F401

# 2. `from mast3r.inference import crop` (spider/inference.py line 12): mast3r @ f5209af has no
#    mast3r/inference.py. `crop` is only called by spider.inference.coarse_to_fine, i.e. the
#    1600-px high-resolution crop path, which the 512 evaluation / this benchmark never runs.
_stub = types.ModuleType("mast3r.inference")


def crop(*args, **kwargs):  # pragma: no cover
    raise NotImplementedError("stub: mast3r.inference.crop is only used by the 1600-px crop path")


_stub.crop = crop
sys.modules["mast3r.inference"] = _stub

# 3. kapture / kapture_localization: imported at module level by dust3r_visloc/datasets/{sevenscenes,
#    inloc,base_colmap}.py, which `dust3r_visloc/datasets/__init__.py` pulls in when spider/inference.py
#    does `from dust3r_visloc.datasets.utils import get_HW_resolution`. They are only used by the
#    visual-localisation dataset loaders (7-Scenes, InLoc, Aachen, Cambridge), never by inference.
#    Placeholder modules: any attribute is a placeholder that raises if it is ever called.
import importlib.abc  # noqa: E402
import importlib.machinery  # noqa: E402

_STUB_ROOTS = ("kapture", "kapture_localization")


class _Placeholder:
    def __init__(self, name):
        self._name = name

    def __getattr__(self, attr):
        if attr.startswith("__"):
            raise AttributeError(attr)
        return _Placeholder(f"{self._name}.{attr}")

    def __call__(self, *a, **k):
        raise NotImplementedError(f"stub: {self._name} (kapture is not installed; visloc datasets only)")


class _StubLoader(importlib.abc.Loader):
    def create_module(self, spec):
        m = types.ModuleType(spec.name)
        m.__path__ = []  # a package, so submodules resolve through the finder too
        m.__getattr__ = lambda attr, _n=spec.name: _Placeholder(f"{_n}.{attr}")
        return m

    def exec_module(self, module):
        pass


class _StubFinder(importlib.abc.MetaPathFinder):
    def find_spec(self, fullname, path=None, target=None):
        if fullname.split(".")[0] in _STUB_ROOTS:
            return importlib.machinery.ModuleSpec(fullname, _StubLoader(), is_package=True)
        return None


sys.meta_path.append(_StubFinder())  # appended: a real kapture, if ever installed, wins

for p in (MAST3R_SRC, SPIDER_SRC):  # spider first on sys.path
    if p not in sys.path:
        sys.path.insert(0, p)
