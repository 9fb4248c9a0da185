"""The machine in a few words, for reports.

A training run is deterministic on one machine but not across CPUs: the same demo trained
other weights on another machine (docs/results.md, "How far one run moves"), most likely
because XLA and oneDNN choose their kernels for the instruction set they find and a few
hundred steps carry the last float bits' differences on. The demo's report therefore names
the CPU it trained on, so two reports can be compared.
"""

from __future__ import annotations

import os
import platform


def describe(cpuinfo: str = "/proc/cpuinfo", cores: int | None = None) -> str:
    """Returns "MODEL NAME (family F, model M), N cores, WIDEST-VECTOR-EXTENSION" for the
    first processor of `cpuinfo` (Linux); what a file lacks is left out, and without the file the
    platform's machine name stands in. `cores`: the cores this process may use (default:
    its CPU affinity)."""
    fields: dict[str, str] = {}
    try:
        with open(cpuinfo) as f:
            for line in f:
                if not line.strip():
                    break  # the end of the first processor's block
                key, _, value = line.partition(":")
                fields.setdefault(key.strip(), value.strip())
    except OSError:
        pass
    name = fields.get("model name") or platform.processor() or platform.machine() or "unknown CPU"
    ids = [f"{k} {fields[key]}" for k, key in (("family", "cpu family"), ("model", "model"))
           if fields.get(key)]
    if ids:
        name += f" ({', '.join(ids)})"
    if cores is None:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    flags = set(fields.get("flags", "").split())
    isa = next((label for flag, label in (("avx512f", "AVX-512"), ("avx2", "AVX2"),
                                          ("avx", "AVX")) if flag in flags), None)
    return ", ".join([name, f"{cores} cores"] + ([isa] if isa else []))
