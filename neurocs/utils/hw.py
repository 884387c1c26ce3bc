"""What the machine can do fast: native bf16 (chooses stage 3's autocast precision under ``bf16: auto``).

On a CPU without native bf16 (no AMX-BF16 and no AVX512-BF16) torch emulates bf16 matmuls, about 4x
slower than float32 (measured 18 vs 70 GFLOP/s on one of our machines, docs/DESIGN.md §7); with AMX it is
several times faster than float32. So ``auto`` means: bf16 where the hardware has it, float32 elsewhere.
"""
from __future__ import annotations

from pathlib import Path

NATIVE_BF16_FLAGS = ("amx_bf16", "avx512_bf16")


def cpu_flags(cpuinfo: str | None = None) -> set[str]:
    """The flags of the first processor in /proc/cpuinfo (empty where it cannot be read)."""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            return set()
    for line in cpuinfo.splitlines():
        if line.startswith("flags") and ":" in line:
            return set(line.split(":", 1)[1].split())
    return set()


def native_bf16(device: str, cpuinfo: str | None = None) -> bool:
    """True where bf16 matmuls run natively: a CUDA device that supports bf16, or a CPU with AMX-BF16 or
    AVX512-BF16 (x86 Linux; elsewhere False, i.e. float32)."""
    if str(device).startswith("cuda"):
        import torch
        return bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
    return any(f in cpu_flags(cpuinfo) for f in NATIVE_BF16_FLAGS)


def resolve_bf16(setting, device: str, cpuinfo: str | None = None) -> bool:
    """A config's ``bf16`` (True, False or "auto") -> whether to autocast to bf16 on this device."""
    if setting == "auto":
        return native_bf16(device, cpuinfo)
    if isinstance(setting, bool):
        return setting
    raise ValueError(f"bf16: {setting!r} is not true, false or auto")


def cpu_model(cpuinfo: str | None = None) -> str:
    """The CPU's model name (/proc/cpuinfo; platform's name elsewhere)."""
    import platform
    try:
        text = Path("/proc/cpuinfo").read_text() if cpuinfo is None else cpuinfo
        for line in text.splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()
