"""Training: the loss goes down, resume is exact, DDP matches one process, bad checkpoints and NaNs."""

from __future__ import annotations

import os
from dataclasses import replace

import pytest
import torch
from micro_config import FAST, micro

from tacocc.errors import DataError
from tacocc.train.checkpoint import latest_checkpoint, load_checkpoint
from tacocc.train.config import apply_overrides
from tacocc.train.data import batch_indices
from tacocc.train.loop import TrainingDiverged, train, unused_parameters


def test_data_order_is_a_function_of_seed_and_step():
    assert batch_indices(10, 0, 3, 2) == batch_indices(10, 0, 3, 2)
    epoch0 = [batch_indices(10, 0, s, 1)[0] for s in range(10)]
    assert sorted(epoch0) == list(range(10))  # one epoch is a permutation
    # two ranks split a step's samples without overlap
    r0, r1 = batch_indices(10, 0, 0, 2, 0, 2), batch_indices(10, 0, 0, 2, 1, 2)
    assert not set(r0) & set(r1)


def test_overrides():
    cfg = apply_overrides(FAST, ["lr=0.5", "amp=false", "steps=9"])
    assert (cfg.lr, cfg.amp, cfg.steps) == (0.5, False, 9)
    with pytest.raises(ValueError, match="'nope' is not one of amp, batch_size"):
        apply_overrides(FAST, ["nope=1"])
    with pytest.raises(ValueError, match="not a int"):
        apply_overrides(FAST, ["steps=many"])


def test_a_few_steps_lower_the_loss(synth_cache, tmp_path):
    torch.manual_seed(0)
    cfg = replace(FAST, steps=8, split="val")  # always the same 3 samples
    rows = train(micro(), cfg, synth_cache, tmp_path / "run", show_progress=False)
    losses = [r["loss"] for r in rows]
    first, last = sum(losses[:3]) / 3, sum(losses[-3:]) / 3
    assert last < 0.9 * first, losses
    assert (tmp_path / "run" / "log.csv").is_file() and (tmp_path / "run" / "training_curve.png").is_file()


def test_resume_reproduces_the_uninterrupted_losses_exactly(synth_cache, tmp_path):
    torch.set_num_threads(1)
    full = train(micro(), FAST, synth_cache, tmp_path / "full", show_progress=False)
    part = train(micro(), FAST, synth_cache, tmp_path / "part", show_progress=False, stop_after=3)
    rest = train(micro(), FAST, synth_cache, tmp_path / "part", resume=True, show_progress=False)
    assert [r["step"] for r in part + rest] == list(range(1, 7))
    assert [r["loss"] for r in part + rest] == [r["loss"] for r in full]


def test_a_run_with_checkpoints_needs_resume(synth_cache, tmp_path):
    train(micro(), replace(FAST, steps=3), synth_cache, tmp_path / "r", show_progress=False)
    with pytest.raises(DataError, match="pass --resume"):
        train(micro(), replace(FAST, steps=3), synth_cache, tmp_path / "r", show_progress=False)


def test_a_corrupt_checkpoint_is_a_clear_error(synth_cache, tmp_path):
    train(micro(), replace(FAST, steps=3), synth_cache, tmp_path / "r", show_progress=False)
    ckpt = latest_checkpoint(tmp_path / "r")
    ckpt.write_bytes(ckpt.read_bytes()[:1000])
    with pytest.raises(DataError, match="corrupt or unreadable checkpoint") as exc:
        train(micro(), replace(FAST, steps=6), synth_cache, tmp_path / "r", resume=True, show_progress=False)
    assert str(ckpt) in str(exc.value)


def test_nan_loss_stops_with_the_step_and_keeps_the_last_good_checkpoint(synth_cache, tmp_path, monkeypatch):
    import tacocc.train.loop as loop

    real = loop.training_loss
    calls = {"n": 0}

    def poisoned(*a, **k):
        terms = real(*a, **k)
        calls["n"] += 1
        if calls["n"] == 5:
            terms["total"] = terms["total"] * float("nan")
        return terms

    monkeypatch.setattr(loop, "training_loss", poisoned)
    with pytest.raises(TrainingDiverged, match="at step 4"):
        train(micro(), FAST, synth_cache, tmp_path / "r", show_progress=False)
    assert load_checkpoint(latest_checkpoint(tmp_path / "r"))["step"] == 3


def test_incompatible_cache_is_refused(synth_cache, tmp_path):
    cfg = micro()
    cfg = replace(cfg, image=replace(cfg.image, image_size=(96, 160)))
    with pytest.raises(DataError, match="incompatible config: images are 256x144"):
        train(cfg, FAST, synth_cache, tmp_path / "r", show_progress=False)


# --- DDP ------------------------------------------------------------------------------------------
def _ddp_worker(rank: int, world: int, cache: str, port: int, out: str) -> None:
    import torch.distributed as dist

    from tacocc.cache.dataset import CacheDataset
    from tacocc.model.batch import collate
    from tacocc.model.objective import training_loss
    from tacocc.model.tacocc import TACOcc

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    dist.init_process_group("gloo", rank=rank, world_size=world)
    torch.manual_seed(0)
    cfg = micro(mode="fixed")
    model = TACOcc(cfg)
    batch = collate([CacheDataset(cache, split="val")[rank]])
    # as tacocc-train does: every parameter gets a gradient, so DDP need not search for unused ones
    assert unused_parameters(model, batch, lambda out: training_loss(out, batch, cfg.loss)["total"]) == []
    ddp = torch.nn.parallel.DistributedDataParallel(model, find_unused_parameters=False)
    training_loss(ddp(batch), batch, cfg.loss)["total"].backward()
    if rank == 0:
        torch.save({n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}, out)
    dist.destroy_process_group()


def test_two_process_ddp_matches_the_mean_of_single_process_gradients(synth_cache, tmp_path):
    """DDP on 2 CPU processes (gloo), one sample each, averages gradients: the same as one process
    computing the two samples' gradients and averaging them."""
    import socket

    import torch.multiprocessing as mp

    from tacocc.cache.dataset import CacheDataset
    from tacocc.model.batch import collate
    from tacocc.model.objective import training_loss
    from tacocc.model.tacocc import TACOcc

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "ddp.pt"
    mp.spawn(_ddp_worker, args=(2, str(synth_cache), port, str(out)), nprocs=2, join=True)
    ddp_grads = torch.load(out)

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the workers: the same rounding, so the same voxels pass the refinement threshold
    torch.manual_seed(0)
    cfg = micro(mode="fixed")
    model = TACOcc(cfg)
    after_init = torch.get_rng_state()  # each DDP rank draws from here (the head's bounded refinement)
    ds = CacheDataset(synth_cache, split="val")
    grads = {}
    for i in range(2):
        torch.set_rng_state(after_init)
        model.zero_grad()
        batch = collate([ds[i]])
        training_loss(model(batch), batch, cfg.loss)["total"].backward()
        for n, p in model.named_parameters():
            if p.grad is not None:
                grads[n] = grads.get(n, 0) + p.grad / 2
    torch.set_num_threads(threads)
    assert set(ddp_grads) <= set(grads) and len(ddp_grads) > 20
    for n, g in ddp_grads.items():
        assert torch.allclose(g, grads[n], rtol=1e-4, atol=1e-6), n


def test_the_unused_parameter_probe_finds_them_and_changes_nothing(synth_cache):
    from tacocc.cache.dataset import CacheDataset
    from tacocc.model.batch import collate
    from tacocc.model.objective import training_loss
    from tacocc.model.tacocc import TACOcc

    batch = collate([CacheDataset(synth_cache, split="val")[0]])
    torch.manual_seed(0)
    cfg = micro()
    model = TACOcc(cfg).train()
    loss = lambda out: training_loss(out, batch, cfg.loss)["total"]  # noqa: E731
    buffers = {n: b.clone() for n, b in model.named_buffers()}
    rng = torch.get_rng_state()
    assert unused_parameters(model, batch, loss) == []
    assert torch.equal(torch.get_rng_state(), rng)  # the probe drew Gumbel noise and refinement samples: put back
    assert all(torch.equal(b, buffers[n]) for n, b in model.named_buffers())  # batch-norm statistics too
    # an image branch that reads only C2 and C3 leaves layer3 and layer4 of the ResNet without gradients
    short = replace(cfg, image=replace(cfg.image, backbone_levels=(2, 3)))
    model = TACOcc(short).train()
    unused = unused_parameters(model, batch, lambda out: training_loss(out, batch, short.loss)["total"])
    assert unused and all(n.startswith(("image.backbone.layer3.", "image.backbone.layer4.")) for n in unused)
    assert len(unused) == sum(
        1 for n, _ in model.named_parameters() if n.startswith(("image.backbone.layer3.", "image.backbone.layer4."))
    )
