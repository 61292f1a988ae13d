"""What a benchmark ran on: CPU model, bf16 support, threads and load, printed beside every table."""
from __future__ import annotations

import os
import platform


def cpu_info() -> tuple[str, str]:
    """(CPU model name, bf16 support as text) from /proc/cpuinfo."""
    model, flags = platform.processor() or "CPU", ""
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name") and model in ("CPU", platform.processor()):
                model = line.split(":", 1)[1].strip()
            elif line.startswith("flags"):
                flags = line
    except OSError:
        pass
    have = [f for f in ("avx512_bf16", "amx_bf16") if f" {f}" in flags]
    return model, ", ".join(have) if have else "no bf16 (avx512_bf16 / amx_bf16 absent)"


def has_bf16() -> bool:
    return not cpu_info()[1].startswith("no bf16")


def loadavg() -> str:
    try:
        return " ".join(open("/proc/loadavg").read().split()[:3])
    except OSError:
        return "n/a"


def machine_line(threads: int | None = None) -> str:
    """One line: model; bf16; threads; cores; load."""
    if threads is None:
        try:
            import torch
            threads = torch.get_num_threads()
        except ImportError:
            threads = os.cpu_count()
    model, bf16 = cpu_info()
    return f"# machine: {model}; {bf16}; {threads} threads of {os.cpu_count()} cores; load {loadavg()}"
