"""What an artifact was made on: the CPU, torch's CPU kernels and torch's version.

Float kernels differ between kinds of CPU (and between torch builds), so the same run id
gives bit-identical curves on the same kind of CPU and torch, and another sample of the
same distribution elsewhere. Every manifest's ``runtime`` records :func:`machine` (it is
not part of the id), and ``esc eval`` warns when the runs it compares came from different
CPUs (:func:`cpu_of`).
"""

from __future__ import annotations

import functools
import platform
from pathlib import Path

CPUINFO = Path("/proc/cpuinfo")
UNKNOWN = "unknown"  # the CPU of a run made before runtime recorded it


def cpu_model(cpuinfo: Path = CPUINFO) -> str:
    """The CPU's model name (Linux's /proc/cpuinfo), else what the platform says."""
    try:
        for line in cpuinfo.read_text(errors="replace").splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name" and value.strip():
                return " ".join(value.split())
    except OSError:
        pass
    return platform.processor() or platform.machine() or UNKNOWN


@functools.cache
def machine() -> dict[str, str]:
    """``runtime``'s record of the machine: ``cpu``, ``cpu_capability`` (the widest vector
    instructions torch's CPU kernels use here: DEFAULT, AVX2, AVX512, ...) and ``torch``."""
    import torch  # here, not at the top: the base layer loads without torch

    return {"cpu": cpu_model(), "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "torch": torch.__version__}


def cpu_of(manifest: dict) -> str:
    """An artifact's kind of CPU as one label, "model (capability)"; :data:`UNKNOWN` for a
    manifest whose runtime does not record it."""
    runtime = manifest.get("runtime")
    runtime = runtime if isinstance(runtime, dict) else {}
    cpu, capability = runtime.get("cpu"), runtime.get("cpu_capability")
    if not isinstance(cpu, str) or not cpu:
        return UNKNOWN
    return f"{cpu} ({capability})" if isinstance(capability, str) and capability else cpu
