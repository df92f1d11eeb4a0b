"""The `m3d` command line: one module per command, plus the shared machinery in `common`/`io`."""
