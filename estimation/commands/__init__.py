"""Subcommands of ``handpose`` that live in a module of their own.

Each module defines ``register(sub, common)``: it adds its parser to the ``handpose`` subparsers ``sub`` (with
``common``, the shared ``-v`` / ``-q`` options, as a parent) and sets ``func`` to the function that runs it, which
takes the parsed arguments and returns the exit code. ``estimation.cli.build_parser`` finds them all.
"""
