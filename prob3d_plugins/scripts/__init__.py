"""prob3d's console scripts (``prob3d-*`` in ``pyproject.toml``), one module each, in nerfstudio's CLI style.

A trained run is ``--load-config RUN/config.yml``, a folder a command writes is ``--output-dir``, a file it writes
``--output-path``; commands with several modes are tyro subcommands (``prob3d-make-scene``, ``prob3d-kplanes``,
``prob3d-manipulate``). Every ``main(argv)`` goes through :func:`prob3d_plugins.scripts.cli.run_tool` (one-line
errors, exit status 2 for bad input), and long jobs show a :mod:`prob3d_plugins.common.progress` bar.
"""
