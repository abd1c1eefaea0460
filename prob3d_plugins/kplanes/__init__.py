"""K-Planes (thesis sec. 5.2-5.4): tri-planes in 3D and hex-planes in 4D, multiscale, Hadamard product, explicit or
hybrid decoder, appearance codes and the space/time regularisers (eqs 5.3-5.5).

- :mod:`.encoding`: the k-planes encoding; :mod:`.field`: the field (hybrid / explicit decoder, proposal fields);
- :mod:`.model`: ``KPlanesModel``; :mod:`.losses`: plane TV, time smoothness, sparse transients;
- :mod:`.dataparsers`: the Blender / D-NeRF parsers with the reference's box; :mod:`.appearance_eval`: Phototourism's
  test-time appearance optimisation (left half) and metrics (right half); :mod:`.benchmark_results`: the
  benchmarks' tables, suite merge and figures; :mod:`.interpret`: the space-time plane images and the static /
  dynamic decomposition (``prob3d-kplanes``).

The method wiring (``kplanes``, ``kplanes-dynamic``, ``kplanes-appearance`` and their ``-small`` presets) is in
``method_configs/kplanes.py``; docs in ``docs/methods/kplanes.md``.
"""
