"""Read-outs of a compiled program (stdlib at import; jax only inside :func:`argument_bytes`): the collectives
of its optimised HLO, its per-device memory and cost, the TPU compiler's out-of-memory refusal, and the HBM
of a chip."""

from __future__ import annotations

import re


class AotError(RuntimeError):
    """A setting this tool cannot compile (bad target, topology, mesh, batch; libtpu missing)."""


GiB = 1 << 30
# Per-chip HBM by ``device.device_kind`` (Cloud TPU system-architecture pages; NVIDIA's data sheets). A
# deviceless TPU topology does not report its memory, so this table is what ``fits`` is judged against.
HBM_BYTES: dict[str, int] = {
    "TPU v4": 32 * GiB,
    "TPU v5 lite": 16 * GiB,  # v5e
    "TPU v5": 95 * GiB,  # v5p
    "TPU v6 lite": 32 * GiB,  # v6e (Trillium)
    "NVIDIA H100 80GB HBM3": 80 * GiB,
    "NVIDIA H100": 80 * GiB,
    "NVIDIA H200": 141 * 10**9,
}
COLLECTIVES = ("all-gather", "reduce-scatter", "all-reduce", "collective-permute", "all-to-all")
_DTYPE_BYTES = {"pred": 1, "s8": 1, "u8": 1, "bf16": 2, "f16": 2, "s16": 2, "u16": 2, "f32": 4, "s32": 4, "u32": 4}
_DTYPE_BYTES.update({"f64": 8, "s64": 8, "u64": 8})
_OP = re.compile(r"=\s*(\(?[^=]*?\)?)\s+(" + "|".join(COLLECTIVES) + r")(-start)?\(")
_SHAPE = re.compile(r"(\w+)\[([\d,]*)\]")


def count_collectives(hlo_text: str) -> dict[str, dict[str, int]]:
    """``{op: {'count': n, 'bytes': result bytes}}`` of the collectives in an HLO module's text (an async
    ``*-start`` counts once, its ``*-done`` not)."""
    out = {op: {"count": 0, "bytes": 0} for op in COLLECTIVES}
    for line in hlo_text.splitlines():
        m = _OP.search(line)
        if not m:
            continue
        result, op = m.group(1), m.group(2)
        out[op]["count"] += 1
        for dtype, dims in _SHAPE.findall(result):
            n = 1
            for d in dims.split(","):
                if d:
                    n *= int(d)
            out[op]["bytes"] += n * _DTYPE_BYTES.get(dtype, 4)
    return out


def hbm_bytes(device_kind: str) -> int | None:
    """Per-chip HBM of a ``device_kind`` from :data:`HBM_BYTES` (``None`` when unknown, e.g. a CPU)."""
    if device_kind in HBM_BYTES:
        return HBM_BYTES[device_kind]
    for kind, n in HBM_BYTES.items():  # GPU names carry suffixes ("NVIDIA H100 80GB HBM3", "... PCIe")
        if kind.startswith("NVIDIA") and device_kind.startswith(kind):
            return n
    return None


def fits(total: int, hbm: int | None) -> bool | None:
    """Whether ``total`` per-device bytes fit ``hbm`` (``None`` when the memory is unknown)."""
    return None if hbm is None else total <= hbm


def memory(compiled) -> dict[str, int]:
    """Per-device bytes of a compiled executable (``memory_analysis()``); ``total`` is the peak XLA plans
    for: arguments + outputs − outputs aliased to donated arguments + temporaries."""
    mem = compiled.memory_analysis()
    if mem is None:
        raise AotError("this backend gives no memory analysis for the compiled program")
    out = {
        "argument": int(mem.argument_size_in_bytes),
        "temp": int(mem.temp_size_in_bytes),
        "output": int(mem.output_size_in_bytes),
        "alias": int(mem.alias_size_in_bytes),
    }
    out["total"] = out["argument"] + out["output"] - out["alias"] + out["temp"]
    out["code"] = int(getattr(mem, "generated_code_size_in_bytes", 0) or 0)
    return out


_OOM = re.compile(r"HLO temporaries \(([\d.]+)([KMGT]?)\) exceeds available HBM \(([\d.]+)([KMGT]?)\)")
_UNIT = {"": 1, "K": 1 << 10, "M": 1 << 20, "G": 1 << 30, "T": 1 << 40}


def out_of_memory(err: BaseException) -> dict | None:
    """``{'temp', 'available', 'message'}`` when ``err`` is the TPU compiler's refusal of a program whose
    temporaries exceed the chip's HBM (``RESOURCE_EXHAUSTED: Ran out of memory on HBM ...``), else ``None``."""
    text = str(err)
    if "RESOURCE_EXHAUSTED" not in text and "Ran out of memory" not in text:
        return None
    m = _OOM.search(text)
    first = text.strip().splitlines()[0][:400]
    if m is None:
        return {"temp": None, "available": None, "message": first}
    temp, available = (round(float(m.group(i)) * _UNIT[m.group(i + 1)]) for i in (1, 3))
    return {"temp": temp, "available": available, "message": first}


def argument_bytes(args) -> int:
    """Bytes one device holds of abstract arguments (``ShapeDtypeStruct``\\ s with shardings): the max over
    devices of the sum of each leaf's shard."""
    import jax
    import numpy as np

    per_device: dict = {}
    for leaf in jax.tree.leaves(args):
        itemsize = 8 if jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key) else np.dtype(leaf.dtype).itemsize
        for device, index in leaf.sharding.devices_indices_map(leaf.shape).items():
            n = 1
            for sl, dim in zip(index, leaf.shape):
                start, stop, _ = sl.indices(dim)
                n *= stop - start
            per_device[device] = per_device.get(device, 0) + n * itemsize
    return max(per_device.values(), default=0)


def cost(compiled) -> tuple[float | None, float | None]:
    """``(flops, bytes_accessed)`` of XLA's cost analysis (``None`` where the backend gives none)."""
    try:
        c = compiled.cost_analysis()
    except Exception:  # noqa: BLE001 - an estimate; some backends do not implement it
        return None, None
    if isinstance(c, list | tuple):
        c = c[0] if c else {}
    c = c or {}
    return c.get("flops"), c.get("bytes accessed")
