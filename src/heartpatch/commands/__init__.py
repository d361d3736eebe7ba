"""Subcommands of the ``heartpatch`` program: one module per command, each with ``register(app)``, listed in
:data:`heartpatch.cli.COMMANDS`. A command imports the compute modules (DOLFINx, MPI, matplotlib) inside its
function, so that ``heartpatch --help`` and a mistyped option answer at once."""
