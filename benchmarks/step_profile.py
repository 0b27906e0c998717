"""Where a training step's time goes, per module, forward and backward (used by bench_model.py).

A staged step computes exactly what ``TACOcc.forward`` + ``training_loss`` + ``backward`` + ``AdamW``
compute, but cuts the graph at every module boundary: each module's outputs are detached into leaf
tensors that the next module consumes. The forward passes run module by module; the backward pass then
runs from the loss back to the image branch one module at a time, each fed the gradients its outputs
received. Every stage is timed on its own, and the stage times add up to one whole training step.

This file only uses module attributes and output dataclasses that every version of the model has
(``model.image``, ``model.lidar``, ``model.fuser``, ``model.rendering``, ``model.head``), so the same
code measures an older checkout of the library (bench_model.py ``--baseline``).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable, Dict, List, Tuple

import torch
from torch import Tensor

STAGES = ("image", "lidar", "fuser", "rendering", "head", "loss")


def _leafify(obj) -> Tuple[object, List[Tuple[Tensor, Tensor]]]:
    """A copy of a dataclass output with every tensor that carries a gradient replaced by a detached
    leaf that requires one; returns the copy and the (original, leaf) pairs."""
    pairs: List[Tuple[Tensor, Tensor]] = []
    changes = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if isinstance(v, Tensor) and v.requires_grad:
            leaf = v.detach().requires_grad_(True)
            pairs.append((v, leaf))
            changes[f.name] = leaf
    return dataclasses.replace(obj, **changes), pairs


def _backward(pairs: List[Tuple[Tensor, Tensor]]) -> None:
    outs, grads = [], []
    for orig, leaf in pairs:
        if leaf.grad is not None:
            outs.append(orig)
            grads.append(leaf.grad)
    if outs:
        torch.autograd.backward(outs, grads)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def staged_step(model, batch, loss_fn: Callable, optimizer) -> Dict[str, Tuple[float, float]]:
    """One training step, module by module: {stage: (forward s, backward s)} plus ``"optimizer"``.

    ``loss_fn(out) -> Tensor`` builds the total loss from a ``TACOccOutput``."""
    from tacocc.model.tacocc import TACOccOutput, lidar_occupancy

    device = batch.images.device
    times: Dict[str, List[float]] = {s: [0.0, 0.0] for s in STAGES}

    def clock() -> float:
        _sync(device)
        return time.perf_counter()

    t = clock()
    image = model.image(batch.images, batch.lidar_to_image)
    times["image"][0] = clock() - t
    t = clock()
    voxels = getattr(batch, "voxels", None)  # a baseline checkout's Batch may have no cached voxels
    lidar = model.lidar(batch.points) if voxels is None else model.lidar(batch.points, voxels)
    times["lidar"][0] = clock() - t
    image_in, image_pairs = _leafify(image)
    lidar_in, lidar_pairs = _leafify(lidar)
    t = clock()
    fused = model.fuser(image_in.features, image_in.occupied, lidar_in.to_dense(), lidar_occupancy(lidar_in))
    times["fuser"][0] = clock() - t
    fused_in, fused_pairs = _leafify(fused)
    extra: Dict[str, Tensor] = {}
    render_pairs: List[Tuple[Tensor, Tensor]] = []
    if getattr(model, "rendering", None) is not None:
        t = clock()
        extra = model.rendering(fused_in, batch, lidar_in)
        times["rendering"][0] = clock() - t
        leaves = {k: v.detach().requires_grad_(True) if v.requires_grad else v for k, v in extra.items()}
        render_pairs = [(extra[k], leaves[k]) for k in extra if extra[k].requires_grad]
        extra = leaves
    t = clock()
    # a head that reads the fused volume from its parts gets them, an older one the dense volume
    head = model.head(fused_in if hasattr(fused_in, "pointwise") else fused_in.features, batch.labels)
    times["head"][0] = clock() - t
    head_in, head_pairs = _leafify(head)
    out = TACOccOutput(head_in.logits, head_in, fused_in, image_in, lidar_in, extra)
    t = clock()
    loss = loss_fn(out)
    times["loss"][0] = clock() - t
    optimizer.zero_grad(set_to_none=True)
    t = clock()
    loss.backward()
    times["loss"][1] = clock() - t
    for stage, pairs in (
        ("head", head_pairs),
        ("rendering", render_pairs),
        ("fuser", fused_pairs),
        ("lidar", lidar_pairs),
        ("image", image_pairs),
    ):
        t = clock()
        _backward(pairs)
        times[stage][1] = clock() - t
    t = clock()
    optimizer.step()
    opt_time = clock() - t
    result = {k: (v[0], v[1]) for k, v in times.items()}
    result["optimizer"] = (opt_time, 0.0)
    return result


def whole_step(model, batch, loss_fn: Callable, optimizer) -> float:
    """One ordinary training step (forward, loss, backward, AdamW) in seconds."""
    device = batch.images.device
    _sync(device)
    t = time.perf_counter()
    out = model(batch)
    loss = loss_fn(out)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    _sync(device)
    return time.perf_counter() - t
