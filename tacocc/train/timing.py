"""Where a training run's time went: data, each module's forward pass, the loss, the backward pass, the
optimiser, logging and checkpoints; printed at the end of ``tacocc-train`` and kept as ``timing.json``.

Module forward times come from forward hooks on the model's top-level branches (``image``, ``lidar``,
``fuser``, ``rendering``, ``head``); on CUDA every boundary synchronises the device so the times belong
to the module that queued the work (a few synchronisations per step). The backward pass is one figure:
autograd runs it as one graph (``benchmarks/bench_model.py`` splits it per module).
"""

from __future__ import annotations

import time
from collections import OrderedDict
from contextlib import contextmanager
from typing import Dict, Iterator, List

import torch

MODULES = ("image", "lidar", "fuser", "rendering", "head")
PHASES = ("data", "forward", "loss", "backward", "optimizer", "logging")


class StepTimer:
    """Accumulates seconds per phase and per module over a run."""

    def __init__(self, model: torch.nn.Module, device: torch.device) -> None:
        self.device = device
        self.seconds: Dict[str, float] = OrderedDict((k, 0.0) for k in PHASES)
        self.modules: Dict[str, float] = OrderedDict()
        self.steps = 0
        self._handles: List = []
        self._open: Dict[str, float] = {}
        for name in MODULES:
            module = getattr(model, name, None)
            if isinstance(module, torch.nn.Module):
                self.modules[name] = 0.0
                self._handles.append(module.register_forward_pre_hook(self._pre(name)))
                self._handles.append(module.register_forward_hook(self._post(name)))

    def _now(self) -> float:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        return time.perf_counter()

    def _pre(self, name: str):
        def hook(module, args):
            self._open[name] = self._now()

        return hook

    def _post(self, name: str):
        def hook(module, args, output):
            start = self._open.pop(name, None)
            if start is not None:
                self.modules[name] += self._now() - start

        return hook

    @contextmanager
    def phase(self, name: str) -> Iterator[None]:
        start = self._now()
        try:
            yield
        finally:
            self.seconds[name] += self._now() - start

    def remove(self) -> None:
        for h in self._handles:
            h.remove()
        self._handles = []

    def as_dict(self) -> Dict[str, object]:
        return {"steps": self.steps, "seconds": dict(self.seconds), "forward_by_module": dict(self.modules)}

    def report(self) -> str:
        """One paragraph: total, per step, and each phase's share (the forward pass split by module)."""
        total = sum(self.seconds.values())
        if total <= 0 or self.steps == 0:
            return "no steps timed"

        def share(s: float) -> str:
            return f"{100 * s / total:.0f}%"

        fwd = ", ".join(f"{k} {share(v)}" for k, v in self.modules.items() if v > 0)
        parts = []
        for k, v in self.seconds.items():
            label = f"{k} {share(v)}" + (f" ({fwd})" if k == "forward" and fwd else "")
            parts.append(label)
        return f"{self.steps} steps in {total:.1f} s ({total / self.steps:.2f} s per step): " + ", ".join(parts)
