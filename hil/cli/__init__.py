"""The command lines: ``args`` (what every command shares, a leaf), ``main`` (``hil``), one module per
subcommand, each registering itself on ``hil``'s subparsers."""
