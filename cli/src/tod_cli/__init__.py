"""The ``tod`` command line: the local stack launcher and the tools around it."""
