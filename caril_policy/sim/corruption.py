"""Camera degradations of the shift axes, in the spirit of ImageNet-C's severities: ``blur``, ``noise``
and ``occlusion``, each at severity 1 (mild) to :data:`SEVERITIES` (strong), named ``"<kind>:<severity>"``
(``"none"``: the clean image). A world's ``corruption`` setting applies one to every camera frame the
policy sees; its random parts (pixel noise, where the occluding patches sit) come from the episode's
own generator, so every arm sees the same degraded frames of a scenario.

=========  ===================================================  ===========================
kind       what                                                 severity 1 .. 4
=========  ===================================================  ===========================
blur       Gaussian blur (sigma in pixels of a 64 px image)     0.5, 1.0, 1.5, 2.5
noise      additive Gaussian pixel noise (std, 0-255 scale)     6, 12, 24, 40
occlusion  black square patches of 20% of the image width,      1, 2, 4, 6 patches
           placed at random once per episode (dirt on a lens)
=========  ===================================================  ===========================
"""

from collections.abc import Callable

import cv2
import numpy as np

SEVERITIES = 4
BLUR_SIGMA = (0.5, 1.0, 1.5, 2.5)  # [px at 64 px width]
NOISE_STD = (6.0, 12.0, 24.0, 40.0)
OCCLUDERS = (1, 2, 4, 6)
OCCLUDER_SIDE = 0.2  # of the image width
KINDS = ("blur", "noise", "occlusion")
NONE = "none"

Corruption = Callable[[np.ndarray], np.ndarray]


def parse_corruption(name: str) -> tuple[str, int] | None:
    """``(kind, severity)`` of ``"<kind>:<severity>"``, ``None`` for ``"none"``; a ValueError otherwise."""
    if name == NONE:
        return None
    kind, _, severity = name.partition(":")
    if kind not in KINDS or not severity.isdigit() or not 1 <= int(severity) <= SEVERITIES:
        raise ValueError(
            f"unknown corruption {name!r}; valid: {NONE!r} or <kind>:<severity> with kind one of {', '.join(KINDS)} "
            f"and severity 1 to {SEVERITIES}"
        )
    return kind, int(severity)


def make_corruption(name: str, image_size: tuple[int, int], rng: np.random.Generator) -> Corruption | None:
    """The frame transform of ``name`` for one episode (``None`` for ``"none"``), drawing from ``rng``."""
    parsed = parse_corruption(name)
    if parsed is None:
        return None
    kind, severity = parsed
    rows, cols = image_size
    if kind == "blur":
        sigma = BLUR_SIGMA[severity - 1] * cols / 64
        return lambda image: cv2.GaussianBlur(image, (0, 0), sigma)
    if kind == "noise":
        std = NOISE_STD[severity - 1]
        return lambda image: np.clip(image + rng.normal(0.0, std, image.shape), 0, 255).astype(np.uint8)
    side = max(1, round(OCCLUDER_SIDE * cols))
    corners = [
        (int(rng.integers(0, rows - side + 1)), int(rng.integers(0, cols - side + 1)))
        for _ in range(OCCLUDERS[severity - 1])
    ]

    def occlude(image: np.ndarray) -> np.ndarray:
        image = image.copy()
        for row, col in corners:
            image[row : row + side, col : col + side] = 0
        return image

    return occlude
