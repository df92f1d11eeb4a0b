"""Neural fields: hash-grid encoding, MLP heads, the coarse field, environment-map background."""
