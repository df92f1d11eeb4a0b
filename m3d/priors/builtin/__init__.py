"""The builtin priors: small models trained on the builtin world (m3d.world), shipped with m3d."""
