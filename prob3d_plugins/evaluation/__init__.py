"""Evaluation: the two-video protocol metrics (masked PSNR/SSIM/LPIPS, depth, disparity, normals, coverage)."""
