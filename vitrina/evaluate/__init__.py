"""Image-quality metrics (PSNR, SSIM, LPIPS when available) and evaluation of runs and assets."""
from vitrina.evaluate.metrics import lpips_available, psnr, ssim

__all__ = ["lpips_available", "psnr", "ssim"]
