"""Host-to-device copies through page-locked buffers.

Copying pageable memory to a GPU is synchronous whatever `non_blocking` says (the driver
first copies it into a page-locked bounce buffer). Each input a worker sends every call
(image patches, proprio, noise) gets one page-locked buffer of its own, reused, and the
copy is queued on the worker's stream. Both workers wait for their stream once per call,
so a buffer is never rewritten while its copy is in flight.
"""

from __future__ import annotations

import torch


class PinnedStaging:
    """`to_device(name, host)`: `host` on the device, through the page-locked buffer called `name`."""

    def __init__(self, device: torch.device) -> None:
        self.device = device
        self._buffers: dict[str, torch.Tensor] = {}

    def to_device(self, name: str, host: torch.Tensor, dtype: torch.dtype | None = None) -> torch.Tensor:
        if self.device.type != "cuda":
            return host.to(self.device, dtype)
        buffer = self._buffers.get(name)
        if buffer is None or buffer.shape != host.shape or buffer.dtype != host.dtype:
            buffer = self._buffers[name] = torch.empty(host.shape, dtype=host.dtype, pin_memory=True)
        buffer.copy_(host)
        return buffer.to(self.device, non_blocking=True).to(dtype)  # cast on the device, not into pageable memory
