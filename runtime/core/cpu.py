"""What the CPU offers this process."""
from __future__ import annotations

import os


def usable_cores() -> int:
    """CPU cores this process may run on (its affinity mask where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


# The SIMD extensions the inference runtimes pick kernels by: AVX2 is what most robot x86 CPUs
# have; AVX-512, VNNI (int8 dot products) and AMX (bf16/int8 tiles) change the figures a lot.
SIMD_FLAGS = ("avx2", "avx512f", "avx512_bf16", "avx512_vnni", "avx_vnni", "amx_bf16", "amx_int8")


def cpu_flags() -> list[str]:
    """Which of ``SIMD_FLAGS`` /proc/cpuinfo lists (empty where it cannot be read)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    have = set(line.split(":", 1)[1].split())
                    return [x for x in SIMD_FLAGS if x in have]
    except OSError:
        pass
    return []


def cpu_model() -> str:
    """The processor's name, the cores this process may use and its SIMD flags, in one line: every
    timing table prints it (timings depend on all three)."""
    import platform
    name = ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    name = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    name = name or platform.processor() or platform.machine()
    flags = cpu_flags()
    return f"{name}, {usable_cores()} cores, {' '.join(flags) if flags else 'no AVX2'}"
