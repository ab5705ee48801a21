"""The command line, ``circumnav`` (:func:`circumnav_jax.cli.main.main`): the parser in
:mod:`~circumnav_jax.cli.parser`, the subcommands in :mod:`~circumnav_jax.cli.commands`."""
