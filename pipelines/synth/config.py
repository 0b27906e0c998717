"""`SynthConfig`: everything that decides the bytes of a synthetic dataset."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Tuple

LIGHTINGS: Tuple[str, ...] = ("day", "dusk", "night")
FILL_MODES: Tuple[str, ...] = ("all", "objects", "none")


@dataclass(frozen=True)
class SynthConfig:
    scenes: int = 4
    frames: int = 20  # keyframes per scene, 2 Hz as in nuScenes
    seed: int = 0
    image_width: int = 400
    image_height: int = 225
    sweeps: int = 9  # lidar sweeps between consecutive keyframes (20 Hz lidar: 9) and before the first
    version: str = "v1.0-trainval"
    val_scenes: int = 1  # the last scenes go to "val"
    fill: str = "objects"  # solid interiors in the labels: all (also buildings), objects, none
    lighting: str = "cycle"  # cycle through day, dusk, day, night by scene; or one of LIGHTINGS
    noise_rate: float = -1.0  # fraction of lidar rays replaced by spurious returns; < 0: per-scene weather
    ego_returns: bool = True  # a few lidar returns from the ego's own body, as real sweeps have
    workers: int = 1
    jpeg_quality: int = 92
    occ3d: bool = False  # also write Occ3D-nuScenes labels (occ3d/gts/..., annotations.json)

    def __post_init__(self) -> None:
        checks = [
            (self.scenes >= 1, f"--scenes must be >= 1, got {self.scenes}"),
            (self.frames >= 1, f"--frames must be >= 1, got {self.frames}"),
            (
                0 <= self.sweeps <= 9,
                f"--sweeps must be 0..9 (sweeps between 2 Hz keyframes of a 20 Hz lidar), got {self.sweeps}",
            ),
            (
                0 <= self.val_scenes < self.scenes or self.scenes == 1 and self.val_scenes <= 1,
                f"--val-scenes must be in 0..scenes-1, got {self.val_scenes} of {self.scenes}",
            ),
            (self.fill in FILL_MODES, f"--fill must be one of {', '.join(FILL_MODES)}, got {self.fill!r}"),
            (
                self.lighting in LIGHTINGS + ("cycle",),
                f"--lighting must be cycle or one of {', '.join(LIGHTINGS)}, got {self.lighting!r}",
            ),
            (self.noise_rate < 0 or self.noise_rate <= 0.2, f"--noise-rate must be <= 0.2, got {self.noise_rate}"),
            (
                16 <= self.image_width <= 4096 and 16 <= self.image_height <= 4096,
                f"--image-size must be between 16x16 and 4096x4096, got {self.image_width}x{self.image_height}",
            ),
            (self.workers >= 1, f"--workers must be >= 1, got {self.workers}"),
            (1 <= self.jpeg_quality <= 100, f"--jpeg-quality must be 1..100, got {self.jpeg_quality}"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ValueError(msg)

    def scene_lighting(self, scene_index: int) -> str:
        if self.lighting != "cycle":
            return self.lighting
        return ("day", "dusk", "day", "night")[scene_index % 4]

    def scene_flavour(self, scene_index: int) -> str:
        """Alternate scenes dominated by large targets (vehicles) and by small targets (people, cones)."""
        return ("large", "small")[scene_index % 2]

    def to_dict(self) -> dict:
        """What decides the output's bytes (so not the number of workers)."""
        d = asdict(self)
        d.pop("workers")
        return d
