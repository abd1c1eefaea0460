"""The two-video evaluation protocol (thesis sec. 5.7, Nerfbusters): train on one capture, evaluate on another.

- :mod:`.dataparser`: ``nerfbusters-data`` (two videos, poses normalised over both);
- :mod:`.visibility`: frustum visibility counts (one home for eq 5.11's V and the evaluation masks);
- :mod:`.metrics`: the protocol metrics as pure functions (masked PSNR/SSIM/LPIPS, depth, disparity, normals,
  coverage); :mod:`.evaluate`: their evaluation of a trained pipeline (and ``prob3d-eval-protocol``'s work);
  :mod:`.pipeline`: ``ProtocolPipeline`` (``ns-eval`` with the protocol metrics); :mod:`.pose_error`: camera pose
  errors;
- :mod:`.results`: metric JSONs as table rows (and ``prob3d-eval-table``'s work); :mod:`.tables`: Table 5.3's
  columns, writing it (Markdown, CSV, per-image panels), reading back the tables ``prob3d-eval-table`` writes, and
  their bars;
- :mod:`.process_videos`: two captures -> a dataset (``prob3d-process-two-videos``); :mod:`.pseudo_gt`: the
  pseudo-ground truth of a real dataset (``prob3d-pseudo-gt``).
"""
