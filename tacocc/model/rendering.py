"""The volume rendering optimization module (paper Sec. 3.2 and "Optimization"), training only.

1. Anchors: the sample's lidar points inside the fusion grid, voxel-filtered at ``point_filter`` metres
   (one centroid per filter cell), plus the centres of the non-empty fused voxels that hold no such
   point (de-duplicated by fusion voxel); at most ``max_anchors``: lidar anchors first, then centres,
   each drawn at random when over the cap.
2. A lightweight 3D conv network (1x1x1 reduce, 3x3x3 conv, linear head) maps the fused features to the
   initial Gaussian parameters ``theta_0`` at the anchors' voxels. The 3x3x3 conv is evaluated at the
   anchors only (:func:`conv3d_at`; the same numbers as ``nn.Conv3d`` there, without the dense volume).
3. ``theta`` per Gaussian (14 numbers, the unconstrained parametrisation 3DGS optimises): mean (3, metres,
   lidar frame), log-scale (3), quaternion (4, w x y z), opacity logit (1), colour logit (3).
4. The inner loop: ``iterations`` Adam steps on a detached copy of ``theta_0`` with
   ``L_rgb = 0.8 L1 + 0.2 D-SSIM`` against the input images (sky masked out), rendered into the six cameras
   at ``1 / downscale`` resolution by :func:`tacocc.ops.rasterize.rasterize`; then
   ``L_pc = sum_i |theta_final_i - theta_0_i|_1`` with ``theta_final`` a constant, so its gradient
   reaches the network and the fused features, and never the inner loop's copies (by default divided by
   the number of Gaussians, see ``RenderingConfig.pc_reduction``).

Returned losses (``RenderingModule.forward``): with ``pc`` on, ``{"rgb": L_rgb(theta_final) (detached,
reported), "pc": L_pc}``, the objective forms ``(1 - lambda) L_occ + lambda L_pc``. The "L_rgb only"
ablation row (``rgb`` on, ``pc`` off) has no inner loop: ``{"rgb": .. (detached), "rgb_init":
L_rgb(theta_0)}`` with grad, the photometric loss of the initial Gaussians flowing straight into the
network, which the objective adds in place of L_pc.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from tacocc.grid import GridSpec
from tacocc.io import PathLike, atomic_path
from tacocc.ops.gaussians import covariance_3d, project_gaussians
from tacocc.ops.precision import autocast_off
from tacocc.ops.rasterize import rasterize
from tacocc.ops.ssim import photometric_loss

NUM_PARAMS = 14
MEAN, LOG_SCALE, QUAT, OPACITY, COLOR = slice(0, 3), slice(3, 6), slice(6, 10), slice(10, 11), slice(11, 14)
BACKENDS = ("torch", "gsplat", "auto")


@dataclass(frozen=True)
class RenderingConfig:
    """The rendering module. ``rgb`` / ``pc`` select the ablation rows: (off, off) no rendering (do not
    attach the module), (on, off) L_rgb only, (on, on) the full module; ``pc`` needs ``rgb``."""

    rgb: bool = True
    pc: bool = True
    max_anchors: int = 4096
    point_filter: float = 0.5  # metres: the voxel filter on the lidar points
    iterations: int = 3  # inner-loop steps T
    lr_means: float = 0.05  # inner-loop Adam step sizes per parameter group (units of theta)
    lr_shape: float = 0.05  # log-scales and quaternions
    lr_opacity: float = 0.1
    lr_color: float = 0.1
    downscale: int = 2  # render and compare at (H / downscale, W / downscale)
    tile_size: int = 16
    hidden: int = 32  # channels of the parameter network
    lambda_dssim: float = 0.2
    # "sum": the paper's literal sum over Gaussians; "mean" divides it by their number. With Adam in the
    # inner loop every entry moves about T * lr whatever the scene, so the sum grows with the anchor count
    # (about 4.5e3 at tiny's 2048 anchors, T = 3) and would swamp L_occ at lambda = 0.2; the mean keeps
    # the per-Gaussian L1 norm of the formula at L_occ's scale (about 2.2).
    pc_reduction: str = "mean"
    init_scale: float = 0.5  # initial Gaussian standard deviation, in fusion voxels
    max_offset: float = 1.0  # largest mean offset from the anchor, in fusion voxels
    init_opacity: float = 0.1
    near: float = 0.2  # metres in front of a camera
    checkpoint: bool = True  # recompute tile chunks in the backward pass (memory bounded by one chunk)
    backend: str = "torch"  # "gsplat" (CUDA only) or "auto" (gsplat when it can serve)

    def __post_init__(self) -> None:
        checks = (
            (self.rgb or not self.pc, "pc needs rgb (the inner loop is driven by L_rgb)"),
            (self.max_anchors >= 1, f"max_anchors must be >= 1, got {self.max_anchors}"),
            (self.point_filter > 0, f"point_filter must be > 0, got {self.point_filter}"),
            (self.iterations >= 1 or not self.pc, f"iterations must be >= 1 with pc, got {self.iterations}"),
            (self.downscale >= 1 and self.tile_size >= 1, "downscale and tile_size must be >= 1"),
            (self.pc_reduction in ("sum", "mean"), f"pc_reduction must be 'sum' or 'mean', got {self.pc_reduction!r}"),
            (0 < self.init_opacity < 1, f"init_opacity must be in (0, 1), got {self.init_opacity}"),
            (self.backend in BACKENDS, f"backend must be one of {BACKENDS}, got {self.backend!r}"),
        )
        for ok, message in checks:
            if not ok:
                raise ValueError(f"RenderingConfig: {message}")

    @property
    def enabled(self) -> bool:
        return self.rgb

    def learning_rates(self) -> Tensor:
        """(14,) inner-loop step size for each entry of theta."""
        lr = torch.empty(NUM_PARAMS)
        lr[MEAN], lr[LOG_SCALE], lr[QUAT] = self.lr_means, self.lr_shape, self.lr_shape
        lr[OPACITY], lr[COLOR] = self.lr_opacity, self.lr_color
        return lr


def tiny_rendering(**overrides) -> RenderingConfig:
    """CPU: 2048 anchors, T = 3, rendered at 72 x 128 (1/2 of the tiny 144 x 256 images)."""
    return RenderingConfig(**{"max_anchors": 2048, "iterations": 3, "downscale": 2, **overrides})


def paper_rendering(**overrides) -> RenderingConfig:
    """GPU: 40k anchors, T = 10, rendered at 224 x 400 (1/4 of 896 x 1600); gsplat when it can serve."""
    return RenderingConfig(
        **{"max_anchors": 40000, "iterations": 10, "downscale": 4, "point_filter": 0.4, "backend": "auto", **overrides}
    )


# --- anchors -----------------------------------------------------------------------------------------


@dataclass
class Anchors:
    positions: Tensor  # (A, 3) metres, lidar frame
    voxels: Tensor  # (A, 4) int64 (batch, x, y, z) on the fusion grid
    from_points: Tensor  # (A,) bool: a lidar anchor (else a voxel centre)

    def of_sample(self, b: int) -> Tensor:
        return torch.nonzero(self.voxels[:, 0] == b).squeeze(1)


def voxel_filter(points: Tensor, size: float) -> Tensor:
    """(P, 3) points -> (Q, 3) centroids, one per occupied ``size`` cube (Q <= P), sorted by cell."""
    if points.shape[0] == 0:
        return points.new_zeros(0, 3)
    cells = torch.floor(points / size).long()
    cells = cells - cells.min(0).values
    span = cells.max(0).values + 1
    key = (cells[:, 0] * span[1] + cells[:, 1]) * span[2] + cells[:, 2]  # unique(dim=0) is 10x slower
    _, inverse = torch.unique(key, return_inverse=True)
    q = int(inverse.max()) + 1
    sums = points.new_zeros(q, 3).index_add_(0, inverse, points)
    counts = torch.bincount(inverse, minlength=q).to(points.dtype)
    return sums / counts.unsqueeze(1)


def select_anchors(
    points: Sequence[Tensor],
    occupied: Tensor,
    grid: GridSpec,
    point_filter: float,
    max_anchors: int,
    generator: Optional[torch.Generator] = None,
) -> Anchors:
    """B x (Ni, >=3) lidar points and (B, X, Y, Z) bool non-empty fused voxels -> `Anchors` (see module doc)."""
    B = occupied.shape[0]
    dev = occupied.device
    lo = torch.tensor(grid.lower, dtype=torch.float32, device=dev)
    size = torch.tensor(grid.size, dtype=torch.float32, device=dev)
    shape = torch.tensor(grid.shape, device=dev)
    pos_all, vox_all, lidar_all = [], [], []
    for b in range(B):
        p = points[b][:, :3].to(device=dev, dtype=torch.float32)
        idx = torch.floor((p - lo) / size).long()
        p = p[((idx >= 0) & (idx < shape)).all(1)]
        p = voxel_filter(p, point_filter)
        p_vox = torch.floor((p - lo) / size).long().clamp(min=torch.zeros_like(shape), max=shape - 1)
        c_vox = torch.nonzero(occupied[b])
        key = lambda v: (v[:, 0] * shape[1] + v[:, 1]) * shape[2] + v[:, 2]  # noqa: E731
        c_vox = c_vox[~torch.isin(key(c_vox), key(p_vox))]
        n_p = min(p.shape[0], max_anchors)
        n_c = min(c_vox.shape[0], max_anchors - n_p)
        pick_p = torch.randperm(p.shape[0], generator=generator, device="cpu")[:n_p].sort().values.to(dev)
        pick_c = torch.randperm(c_vox.shape[0], generator=generator, device="cpu")[:n_c].sort().values.to(dev)
        c_vox = c_vox[pick_c]
        pos_all += [p[pick_p], lo + (c_vox.float() + 0.5) * size]
        vox = torch.cat([p_vox[pick_p], c_vox])
        vox_all.append(torch.cat([vox.new_full((vox.shape[0], 1), b), vox], 1))
        lidar_all.append(torch.arange(vox.shape[0], device=dev) < n_p)
    return Anchors(torch.cat(pos_all), torch.cat(vox_all), torch.cat(lidar_all))


# --- the parameter network ---------------------------------------------------------------------------


def conv3d_at(volume: Tensor, voxels: Tensor, weight: Tensor, bias: Optional[Tensor]) -> Tensor:
    """``nn.Conv3d`` (kernel 3, padding 1) evaluated at given voxels only: (B, C, X, Y, Z) volume,
    (A, 4) (batch, x, y, z), (O, C, 3, 3, 3) weight, (O,) bias -> (A, O)."""
    O, C = weight.shape[:2]
    padded = F.pad(volume, (1, 1, 1, 1, 1, 1)).permute(0, 2, 3, 4, 1)  # (B, X+2, Y+2, Z+2, C)
    k = torch.arange(3, device=voxels.device)
    off = torch.stack(torch.meshgrid(k, k, k, indexing="ij"), -1).reshape(27, 3)
    at = voxels[:, None, 1:] + off  # (A, 27, 3) in padded coordinates: x - 1 + k + 1
    patch = padded[voxels[:, :1].expand(-1, 27), at[..., 0], at[..., 1], at[..., 2]]  # (A, 27, C)
    out = torch.einsum("akc,ock->ao", patch, weight.reshape(O, C, 27))
    return out if bias is None else out + bias


class GaussianParamNet(nn.Module):
    """Fused features (B, C, X, Y, Z) at anchor voxels (A, 4) -> (A, 14) raw Gaussian parameters."""

    def __init__(self, in_channels: int, hidden: int = 32) -> None:
        super().__init__()
        self.reduce = nn.Conv3d(in_channels, hidden, 1)
        self.conv = nn.Conv3d(hidden, hidden, 3, padding=1)
        self.head = nn.Linear(hidden, NUM_PARAMS)
        nn.init.normal_(self.head.weight, std=1e-3)  # start at the configured initial Gaussians
        nn.init.zeros_(self.head.bias)

    def forward(self, features: Tensor, voxels: Tensor) -> Tensor:
        x = F.relu(self.reduce(features))
        x = F.relu(conv3d_at(x, voxels, self.conv.weight, self.conv.bias))
        return self.head(x)


def initial_parameters(raw: Tensor, anchors: Anchors, voxel_size: Tensor, cfg: RenderingConfig) -> Tensor:
    """(A, 14) network output -> theta_0 (A, 14): the anchor plus a bounded offset, log-scales around
    ``init_scale`` voxels, identity rotation, ``init_opacity``, grey."""
    mean = anchors.positions + cfg.max_offset * voxel_size * torch.tanh(raw[:, MEAN])
    log_scale = torch.log(cfg.init_scale * voxel_size) + raw[:, LOG_SCALE]
    quat = raw[:, QUAT] + raw.new_tensor([1.0, 0.0, 0.0, 0.0])
    opacity = raw[:, OPACITY] + math.log(cfg.init_opacity / (1 - cfg.init_opacity))
    return torch.cat([mean, log_scale, quat, opacity, raw[:, COLOR]], 1)


# --- rendering, the inner loop, the consistency loss ---------------------------------------------------


def render_views(
    theta: Tensor,
    lidar_to_image: Tensor,
    image_hw: Tuple[int, int],
    tile_size: int = 16,
    near: float = 0.2,
    backend: str = "torch",
    checkpoint: bool = False,
) -> Tuple[Tensor, Tensor]:
    """theta (A, 14), cameras (N, 4, 4) at ``image_hw`` -> (N, 3, H, W) images on black and (N, H, W) alpha."""
    means = theta[:, MEAN]
    scales = torch.exp(theta[:, LOG_SCALE].clamp(max=math.log(50.0)))
    opac = torch.sigmoid(theta[:, OPACITY].squeeze(1))
    colors = torch.sigmoid(theta[:, COLOR])
    proj = project_gaussians(means, covariance_3d(scales, theta[:, QUAT]), opac, lidar_to_image, image_hw, near=near)
    use_gsplat = backend == "gsplat" or (backend == "auto" and theta.is_cuda and _gsplat_ready())
    if use_gsplat:
        from tacocc.ops.gsplat_backend import rasterize_gsplat

        rgb, alpha = rasterize_gsplat(
            proj.means2d, proj.conics, colors, opac, proj.depths, proj.radii, image_hw, tile_size
        )
    else:
        rgb, alpha = rasterize(
            proj.means2d, proj.conics, colors, opac, proj.depths, proj.radii, image_hw, tile_size, checkpoint=checkpoint
        )
    return rgb.permute(0, 3, 1, 2), alpha


def _gsplat_ready() -> bool:
    from tacocc.ops.gsplat_backend import gsplat_unavailable_reason

    return gsplat_unavailable_reason() is None


def refine_parameters(
    theta0: Tensor,
    loss_fn: Callable[[Tensor], Tensor],
    iterations: int,
    lr: Tensor,
    betas: Tuple[float, float] = (0.9, 0.999),
    eps: float = 1e-15,
) -> Tuple[Tensor, List[float]]:
    """The inner loop: Adam on a detached copy of theta0 (A, P) for ``iterations`` steps of ``loss_fn``,
    with a step size per column ``lr`` (P,). Returns theta_final (detached, no grad) and the losses seen."""
    theta = theta0.detach().clone()
    m, v = torch.zeros_like(theta), torch.zeros_like(theta)
    lr = lr.to(theta)
    losses: List[float] = []
    for step in range(1, iterations + 1):
        with torch.enable_grad():
            t = theta.requires_grad_(True)
            loss = loss_fn(t)
            # nothing visible (no anchors, or all off-screen): the images do not depend on theta
            grad = torch.autograd.grad(loss, t)[0] if loss.requires_grad else torch.zeros_like(t)
        losses.append(float(loss.detach()))
        with torch.no_grad():
            theta = theta.detach()
            m.mul_(betas[0]).add_(grad, alpha=1 - betas[0])
            v.mul_(betas[1]).addcmul_(grad, grad, value=1 - betas[1])
            m_hat = m / (1 - betas[0] ** step)
            v_hat = v / (1 - betas[1] ** step)
            theta = theta - lr * m_hat / (v_hat.sqrt() + eps)
    return theta.detach(), losses


def consistency_loss(theta_final: Tensor, theta0: Tensor, reduction: str = "sum") -> Tensor:
    """``L_pc = sum_i |theta_final_i - theta0_i|_1`` (Formula 2), theta_final held constant; ``"mean"``
    divides by the number of Gaussians."""
    per_gaussian = (theta_final.detach() - theta0).abs().sum(-1)
    return per_gaussian.sum() if reduction == "sum" else per_gaussian.sum() / max(per_gaussian.numel(), 1)


def prepare_targets(
    images: Tensor, lidar_to_image: Tensor, sky_masks: Optional[Tensor], downscale: int
) -> Tuple[Tensor, Tensor, Tensor, Tuple[int, int]]:
    """(B, N, 3, H, W) images, (B, N, 4, 4) cameras, (B, N, H, W) sky or None -> images and valid masks
    at (H // downscale, W // downscale) (area-averaged; a pixel is valid when none of its block is sky),
    and the cameras rescaled to that size."""
    B, N, _, H, W = images.shape
    h, w = H // downscale, W // downscale
    target = F.interpolate(images.reshape(B * N, 3, H, W).float(), size=(h, w), mode="area").reshape(B, N, 3, h, w)
    if sky_masks is None:
        valid = torch.ones(B, N, h, w, dtype=torch.bool, device=images.device)
    else:
        sky = F.interpolate(sky_masks.reshape(B * N, 1, H, W).float(), size=(h, w), mode="area")
        valid = (sky == 0).reshape(B, N, h, w)
    scale = torch.tensor([w / W, h / H, 1.0, 1.0], dtype=lidar_to_image.dtype, device=lidar_to_image.device)
    return target, valid, lidar_to_image * scale[:, None], (h, w)


@dataclass
class RenderResult:
    losses: Dict[str, Tensor]
    anchors: Anchors
    rgb_initial: float  # L_rgb of theta_0, batch mean
    rgb_final: float  # L_rgb after the inner loop (equal to rgb_initial without it)
    inner_losses: List[float]  # the inner loop's L_rgb at each step
    rendered: Optional[Tensor] = None  # (B, N, 3, h, w) from the final parameters, when asked for
    target: Optional[Tensor] = None  # (B, N, 3, h, w)
    valid: Optional[Tensor] = None  # (B, N, h, w)


class RenderingModule(nn.Module):
    """Plugs into ``TACOcc.rendering``: ``forward(fused, batch, lidar) -> losses`` in training."""

    def __init__(self, config: RenderingConfig, in_channels: int) -> None:
        super().__init__()
        if not config.enabled:
            raise ValueError("RenderingConfig with rgb off means no rendering: leave TACOcc.rendering as None")
        self.cfg = config
        self.net = GaussianParamNet(in_channels, config.hidden)
        self.register_buffer("lr", config.learning_rates(), persistent=False)
        # set by a caller that wants the next forward's images (the training loop's TensorBoard pictures)
        self.keep_next_images = False
        self.last_result: Optional[RenderResult] = None

    def forward(self, fused, batch, lidar) -> Dict[str, Tensor]:
        keep, self.keep_next_images = self.keep_next_images, False
        result = self.run(fused, batch, lidar, keep_images=keep)
        self.last_result = result if keep else None
        return result.losses

    def run(
        self, fused, batch, lidar, keep_images: bool = False, generator: Optional[torch.Generator] = None
    ) -> RenderResult:
        """`tacocc.model.fuser.FusedVolume`, `tacocc.model.batch.Batch`, `LidarVolume` (for its grid) ->
        `RenderResult`."""
        cfg, grid = self.cfg, lidar.grid
        features = fused.features
        if tuple(features.shape[2:]) != tuple(grid.shape):
            raise ValueError(f"fused features {tuple(features.shape)} do not match the fusion grid {grid.shape}")
        occupied = features.detach().abs().amax(1) > 0
        if batch.points is None:
            raise ValueError("the rendering module places its Gaussians at the batch's points: the batch has none")
        anchors = select_anchors(batch.points, occupied, grid, cfg.point_filter, cfg.max_anchors, generator)
        raw = self.net(features, anchors.voxels)
        # The Gaussians, their rendering and the inner loop in float32 (at least), with autocast off: a
        # transmittance product and an Adam loop in bf16 lose the image (NaN losses under CPU bf16).
        with autocast_off(features.device):
            return self._render(
                raw.to(torch.promote_types(raw.dtype, torch.float32)), anchors, batch, grid, keep_images
            )

    def _render(self, raw: Tensor, anchors: Anchors, batch, grid: GridSpec, keep_images: bool) -> RenderResult:
        cfg = self.cfg
        device = raw.device
        voxel = torch.tensor(grid.size, dtype=raw.dtype, device=device)
        theta0 = initial_parameters(raw, anchors, voxel, cfg)
        target, valid, cams, hw = prepare_targets(
            batch.images.to(device),
            batch.lidar_to_image.to(device),
            None if batch.sky_masks is None else batch.sky_masks.to(device),
            cfg.downscale,
        )
        target = target.to(raw.dtype)
        rows = [anchors.of_sample(b) for b in range(target.shape[0])]

        def render(theta: Tensor, checkpoint: bool) -> Tensor:
            return torch.stack(
                [
                    render_views(theta[r], cams[b], hw, cfg.tile_size, cfg.near, cfg.backend, checkpoint)[0]
                    for b, r in enumerate(rows)
                ]
            )

        def l_rgb(images: Tensor) -> Tensor:  # the batch mean of the per-sample photometric loss
            return torch.stack(
                [photometric_loss(images[b], target[b], valid[b], cfg.lambda_dssim) for b in range(len(rows))]
            ).mean()

        images = None
        if cfg.pc:
            theta_final, inner = refine_parameters(
                theta0, lambda t: l_rgb(render(t, cfg.checkpoint)), cfg.iterations, self.lr
            )
            with torch.no_grad():
                images = render(theta_final, False)
                rgb_final = l_rgb(images)
            losses = {"rgb": rgb_final, "pc": consistency_loss(theta_final, theta0, cfg.pc_reduction)}
            rgb_initial = inner[0]
        else:
            rgb_init = l_rgb(render(theta0, cfg.checkpoint)) + 0.0 * theta0.sum()  # in the graph even if nothing shows
            losses = {"rgb": rgb_init.detach(), "rgb_init": rgb_init}
            inner, rgb_initial, rgb_final = [], float(rgb_init.detach()), rgb_init.detach()
            if keep_images:
                with torch.no_grad():
                    images = render(theta0.detach(), False)
        kept = (images, target, valid) if keep_images else (None, None, None)
        return RenderResult(losses, anchors, rgb_initial, float(rgb_final), inner, *kept)


def render_grid(rendered: Tensor, real: Tensor, valid: Optional[Tensor] = None, gap: int = 2) -> np.ndarray:
    """(2 H + gap, N W + (N - 1) gap, 3) uint8: the real views on top, the rendered ones below (the paper's
    Fig. layout). rendered, real: (N, 3, H, W) in [0, 1]; valid (N, H, W) bool greys out masked (sky)
    pixels of the real row when given."""
    if rendered.shape != real.shape or rendered.dim() != 4 or rendered.shape[1] != 3:
        raise ValueError(
            f"rendered and real must be (N, 3, H, W) of one shape, got {tuple(rendered.shape)}, {tuple(real.shape)}"
        )
    N, _, H, W = real.shape
    top = real.detach().float().cpu().clamp(0, 1)
    if valid is not None:
        top = torch.where(valid.cpu().unsqueeze(1), top, 0.5 * top + 0.25)
    canvas = np.full((2 * H + gap, N * W + (N - 1) * gap, 3), 255, dtype=np.uint8)
    for row, views in enumerate((top, rendered.detach().float().cpu().clamp(0, 1))):
        for n in range(N):
            y, x = row * (H + gap), n * (W + gap)
            canvas[y : y + H, x : x + W] = (views[n].permute(1, 2, 0).numpy() * 255 + 0.5).astype(np.uint8)
    return canvas


def save_render_grid(
    path: PathLike, rendered: Tensor, real: Tensor, valid: Optional[Tensor] = None, gap: int = 2
) -> None:
    """Write :func:`render_grid` as a PNG, atomically."""
    from PIL import Image

    canvas = render_grid(rendered, real, valid, gap)
    with atomic_path(path) as tmp:
        Image.fromarray(canvas).save(tmp, format="PNG")
