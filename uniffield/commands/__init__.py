"""The ``uniffield`` subcommands: one module per subcommand, each with a ``run(cfg)``.

``uniffield <name> [overrides]`` composes ``conf/<name>.yaml`` with Hydra and calls
``uniffield.commands.<name>.run(cfg)`` (:mod:`uniffield.cli` only dispatches). What several
subcommands share (run directory, frame streaming, grids, camera files, checkpoints) lives in
:mod:`~uniffield.commands.common`; the novel-view panels in :mod:`~uniffield.commands.panels`.
A new subcommand is a module here with a ``run(cfg)``, a primary config ``conf/<name>.yaml``
and a line in :data:`uniffield.cli.SUBCOMMANDS`.
"""
