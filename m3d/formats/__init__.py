"""Every byte m3d reads or writes: the checkpoint format, mesh exchange, images."""
