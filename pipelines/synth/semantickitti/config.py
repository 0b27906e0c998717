"""`KittiSynthConfig`: everything that decides the bytes of a synthetic SemanticKITTI dataset.

Kept apart from `SynthConfig` so that the nuScenes layout's config (and so its bytes) never changes.
The world itself is built from `world_config()`, a `SynthConfig` with no sweeps: the scans of a
sequence run from t = 0 to the last labelled frame at (frames - 1) * 0.5 s, 10 Hz.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Dict, List, Tuple

from ..config import FILL_MODES, LIGHTINGS, SynthConfig

KITTI_IMAGE_SIZE: Tuple[int, int] = (1241, 376)  # width, height of KITTI's image_2 (sequences 00-02)
SCANS_PER_FRAME = 5  # SemanticKITTI labels every 5th scan: 10 Hz velodyne, labelled frames at 2 Hz
SCAN_INTERVAL = 0.1  # seconds between velodyne scans


@dataclass(frozen=True)
class KittiSynthConfig:
    scenes: int = 4  # sequences 00, 01, ...
    frames: int = 20  # labelled frames per sequence; each sequence has 5 * (frames - 1) + 1 scans
    seed: int = 0
    image_width: int = KITTI_IMAGE_SIZE[0]
    image_height: int = KITTI_IMAGE_SIZE[1]
    val_scenes: int = 1  # the last scenes before the test scenes go to "val"
    test_scenes: int = 0  # the last scenes: no .label / .invalid / .occluded, as the SemanticKITTI test set
    fill: str = "objects"  # solid interiors in the labels: all (also buildings), objects, none
    lighting: str = "cycle"
    noise_rate: float = -1.0  # fraction of lidar rays replaced by spurious returns; < 0: per-scene weather
    ego_returns: bool = True  # a few returns from the ego's own body (tacocc_prep.lidar.KITTI_EGO_BOX_*)
    azimuth_step_deg: float = 0.35  # HDL-64E column spacing; the real sensor's 0.08 deg costs 4x more CPU
    workers: int = 1

    def __post_init__(self) -> None:
        held_out = self.val_scenes + self.test_scenes
        checks = [
            (self.scenes >= 1, f"--scenes must be >= 1, got {self.scenes}"),
            (self.frames >= 1, f"--frames must be >= 1, got {self.frames}"),
            (self.val_scenes >= 0 and self.test_scenes >= 0, "--val-scenes and --test-scenes must be >= 0"),
            (
                held_out < self.scenes or self.scenes == 1 and held_out <= 1,
                f"--val-scenes + --test-scenes must leave a train scene: {self.val_scenes} + {self.test_scenes} of {self.scenes}",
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
            (
                0.05 <= self.azimuth_step_deg <= 5.0,
                f"--azimuth-step must be 0.05..5 degrees, got {self.azimuth_step_deg}",
            ),
            (self.workers >= 1, f"--workers must be >= 1, got {self.workers}"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ValueError(msg)

    @property
    def scans(self) -> int:
        """Velodyne scans (and images) per sequence: every scan from labelled frame 0 to the last one."""
        return SCANS_PER_FRAME * (self.frames - 1) + 1

    def world_config(self) -> SynthConfig:
        """The `SynthConfig` the shared world builder reads (flavour, lighting, weather, duration)."""
        return SynthConfig(
            scenes=self.scenes,
            frames=self.frames,
            seed=self.seed,
            image_width=self.image_width,
            image_height=self.image_height,
            sweeps=0,
            val_scenes=0,
            fill=self.fill,
            lighting=self.lighting,
            noise_rate=self.noise_rate,
            ego_returns=self.ego_returns,
        )

    def split_of(self, index: int) -> str:
        """train for the first scenes, then --val-scenes val scenes, then --test-scenes test scenes."""
        if index >= self.scenes - self.test_scenes:
            return "test"
        if index >= self.scenes - self.test_scenes - self.val_scenes:
            return "val"
        return "train"

    def splits(self) -> Dict[str, List[str]]:
        out: Dict[str, List[str]] = {"train": [], "val": [], "test": []}
        for i in range(self.scenes):
            out[self.split_of(i)].append(sequence_name(i))
        return out

    def to_dict(self) -> dict:
        """What decides the output's bytes (so not the number of workers)."""
        d = asdict(self)
        d.pop("workers")
        return d


def sequence_name(index: int) -> str:
    """Scene index -> SemanticKITTI sequence folder name: 0 -> "00", 12 -> "12"."""
    return f"{index:02d}"


def scan_name(scan: int) -> str:
    return f"{scan:06d}"
