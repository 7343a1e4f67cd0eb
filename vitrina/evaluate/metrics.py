"""Image-quality metrics on float images in [0, 1], ``(H, W, 3)``."""
from __future__ import annotations

import numpy as np
from skimage.metrics import structural_similarity


def psnr(image: np.ndarray, reference: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Peak signal-to-noise ratio in dB (peak 1.0); ``mask: (H, W)`` bool restricts it to those pixels."""
    diff = np.asarray(image, np.float64) - np.asarray(reference, np.float64)
    if mask is not None:
        diff = diff[np.asarray(mask, bool)]
    mse = float(np.mean(diff ** 2))
    return float("inf") if mse == 0 else -10.0 * np.log10(mse)


def ssim(image: np.ndarray, reference: np.ndarray) -> float:
    """Structural similarity with the usual settings of NeRF papers (Gaussian window, sigma 1.5)."""
    return float(structural_similarity(np.asarray(image, np.float64), np.asarray(reference, np.float64),
                                       channel_axis=-1, data_range=1.0, gaussian_weights=True, sigma=1.5,
                                       use_sample_covariance=False))


def lpips_available() -> bool:
    """LPIPS needs the `lpips` package and its weights, which depend on torchvision: not installable
    here (docs/benchmarks.md, "Platform"), so it is reported as unavailable unless it imports."""
    try:
        import lpips  # noqa: F401
    except Exception:
        return False
    return True
