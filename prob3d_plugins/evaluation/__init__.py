"""Evaluation metrics and the evaluations that use them.

- :mod:`.image_metrics`: the one PSNR of the package (``psnr``, ``psnr_from_mse``);
- :mod:`.protocol_metrics`: the two-video protocol metrics (masked PSNR/SSIM/LPIPS, depth, disparity, normals,
  coverage), as pure functions; :mod:`.protocol`: their evaluation of a trained pipeline;
- :mod:`.removal`: object-removal metrics (in-mask PSNR/SSIM, reprojection consistency, the 2D inpainting baseline);
- :mod:`.uncertainty`: uncertainty metrics (sparsification / AUSE, NLL, interval coverage, best-of-N);
- :mod:`.pose_error`: camera pose errors.
"""
