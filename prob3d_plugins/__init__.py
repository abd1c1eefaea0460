"""prob3d: methods of a thesis on probabilistic 3D reconstruction as nerfstudio plugins, one package per method.

``kplanes``, ``nerfbusters``, ``protocol`` (two-video evaluation), ``disentangle``, ``triplane`` (triplane-latent
conditional NeRF) and ``laplace`` (deduced uncertainty) build on ``scenes`` (toy scenes with exact ground truth) and
``common``; ``scripts`` holds the thin ``prob3d-*`` CLIs and ``method_configs`` the nerfstudio wiring.
"""

from prob3d_plugins.common import moved_modules as _moved_modules

_moved_modules.install()
