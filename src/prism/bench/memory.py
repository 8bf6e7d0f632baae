"""Peak memory of a piece of work: CUDA allocator peak on GPU, process peak RSS on CPU.

On Linux, writing "5" to /proc/self/clear_refs resets the peak resident set size (VmHWM),
so one process can measure many pieces of work one after another.
"""

from __future__ import annotations

import ctypes
import gc

import torch

try:  # glibc: fixed mmap threshold so freed tensors go back to the OS and the peak RSS is honest
    _libc = ctypes.CDLL("libc.so.6")
    _libc.mallopt(-3, 128 * 1024)  # M_MMAP_THRESHOLD; setting it disables glibc's dynamic threshold
except (OSError, AttributeError):
    _libc = None


def _status_kb(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise RuntimeError(f"{field} not in /proc/self/status")


class PeakMemory:
    """``with PeakMemory(device) as pm: work()`` then ``pm.peak_bytes`` (above the level at entry)."""

    def __init__(self, device: str = "cpu"):
        self.device = torch.device(device)
        self.peak_bytes = 0

    def __enter__(self) -> "PeakMemory":
        gc.collect()
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            torch.cuda.reset_peak_memory_stats(self.device)
            self._base = torch.cuda.memory_allocated(self.device)
        else:
            if _libc is not None:
                _libc.malloc_trim(0)
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")
            self._base = _status_kb("VmRSS") * 1024
        return self

    def __exit__(self, *exc) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            peak = torch.cuda.max_memory_allocated(self.device)
        else:
            peak = _status_kb("VmHWM") * 1024
        self.peak_bytes = max(0, peak - self._base)
