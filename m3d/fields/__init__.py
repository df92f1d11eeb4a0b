"""Neural fields: hash-grid encoding, MLP heads, the coarse neural field, environment-map background."""
