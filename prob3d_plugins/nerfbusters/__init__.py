"""Nerfbusters (thesis sec. 5.6): a local 3D diffusion prior over 32^3 occupancy cubes, density score distillation
sampling (DSDS), importance-sampled cubes and the visibility loss, as a fine-tune of a nerfacto run (the paper's base)
or of a K-Planes run.

- :mod:`.cube_data`: cubes cut online from meshes; :mod:`.unet3d`: the prior's 3D U-Net; :mod:`.cube_prior`:
  ``CubePrior`` (DDPM loss, one-step denoising for DSDS, sampling; diffusers format);
- :mod:`.cube_sampling`: where cubes are placed (occupancy-weighted and uniform);
- :mod:`.losses`: DSDS, the visibility loss and the sparsity / TV baselines; :mod:`.terms`: those terms in a training
  step of any proposal-sampled field; :mod:`.model` (on nerfacto), :mod:`.kplanes_model` (on K-Planes) and
  :mod:`.pipeline`.

Builds on the two-video protocol: the visibility loss uses its frustum counts (:mod:`prob3d_plugins.protocol.visibility`)
and the pipeline evaluates with :class:`prob3d_plugins.protocol.pipeline.ProtocolPipeline`. Builds on K-Planes for
its second base (:mod:`prob3d_plugins.kplanes.model`).
"""
