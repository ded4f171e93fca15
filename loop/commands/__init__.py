"""Sub-commands of ``gripforge``, one module each.

Every module here exposes ``register(subparsers)``, which adds its parser(s)
with ``set_defaults(func=...)``; a command function takes the parsed
arguments and returns the exit code. :data:`loop.cli.COMMAND_MODULES` lists
the modules the CLI loads. :mod:`loop.commands.reference` writes the command
reference of ``docs/cli.md`` from the parser.
"""
