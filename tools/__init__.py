"""imloc.tools: the `imloc` command line."""
