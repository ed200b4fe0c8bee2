"""Let torchvision 0.28.0 (PyPI, CUDA-linked _C.so) import next to torch 2.13.0+cpu.

torchvision's compiled ops (_C.so) link libtorch_cuda.so, which the CPU torch wheel lacks, so the
extension does not load (torchvision then reports _has_ops() == False). torchvision 0.28's
_meta_registrations.py still calls torch.library.register_fake("torchvision::nms") unguarded,
which raises "operator torchvision::nms does not exist" and aborts `import torchvision`.
This shim turns register_fake for torchvision:: operators into a no-op. Fake/meta kernels are only
used when tracing with FakeTensors (torch.compile / export); nms/roi_align are never called by
SPIDER. torchvision.models.vgg19_bn (pure Python nn.Module code) is unaffected. No math changes.
"""

import torch.library as _L

_orig_register_fake = _L.register_fake


def _register_fake(op, *args, **kwargs):
    name = op if isinstance(op, str) else getattr(op, "_name", "")
    if isinstance(name, str) and name.startswith("torchvision::"):
        if args and callable(args[0]):
            return args[0]
        return lambda fn: fn
    return _orig_register_fake(op, *args, **kwargs)


_L.register_fake = _register_fake
