"""Volumetric disentanglement (thesis ch. 6): full and background volumes, the foreground by subtraction (eqs 6.2-6.3),
and 3D edits (removal, transformation, camouflage, non-negative inpainting, CLIP semantic editing).

- :mod:`.dataparser` and :mod:`.foreground_masks`: ``prob3d-masked`` data and masks in every batch;
- :mod:`.model`: ``DisentangledModel``; :mod:`.volume_mixing`: mixing the volumes; :mod:`.losses`;
- :mod:`.edit_fields`, :mod:`.bounds`, :mod:`.tasks`, :mod:`.clip_model`: the manipulations; :mod:`.manipulate`: their
  settings and :func:`~.manipulate.run` (a manipulation rendered to a folder; ``prob3d-manipulate`` calls it);
- :mod:`.removal_metrics`: in-mask PSNR/SSIM, reprojection consistency, the 2D inpainting baseline.
- :mod:`.scene_copies`: a scene with 2D-inpainted images or noisy masks for training (the removal benchmarks).

Builds on K-Planes: the model is a :class:`prob3d_plugins.kplanes.model.KPlanesModel` with a second (background)
k-planes field, and the masked data parser extends :mod:`prob3d_plugins.scenes.dataparser`.
"""
